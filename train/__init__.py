"""DVGFormer and the RT-1-style baseline, reading only the final manifest. Not built yet."""
