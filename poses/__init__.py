"""Camera poses: the maths every layer above shares (SPEC §1 conventions).

Depends on numpy, scipy and pyarrow only (``video.py`` opens PyAV lazily, inside its
functions), so training, the simulator and the annotator can use it without pulling in
COLMAP or filterpy. Quaternions are (w, x, y, z) throughout.

- ``quaternion``: Hamilton product, exp/log, rotation matrices, sign continuity.
- ``path``: relative poses, local motions and their inverse, the horizontal flip,
  resampling to an exact frame grid, interpolation between known poses.
- ``align``: Sim(3) (Umeyama) alignment and the absolute trajectory error.
- ``io``: TUM text and COLMAP model files (read without pycolmap).
- ``video``: the one PyAV decode helper (probe, frames nearest given times).
"""
FPS = 15
"""Frames per second of every camera path in the project (the paper samples at 15 fps)."""
