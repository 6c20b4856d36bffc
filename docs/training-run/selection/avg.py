"""Weight average (SWA-style probe) of kept checkpoints: avg.py OUT CK1 CK2 ..."""
import sys, shutil, json
from pathlib import Path
from safetensors.torch import load_file, save_file
out, cks = Path(sys.argv[1]), sys.argv[2:]
shutil.rmtree(out, ignore_errors=True); out.mkdir(parents=True)
states = [load_file(f"{c}/model.safetensors") for c in cks]
avg = {k: sum(s[k].double() for s in states).div(len(states)).to(states[0][k].dtype) for k in states[0]}
save_file(avg, out / "model.safetensors")
shutil.copy(f"{cks[-1]}/checkpoint.json", out / "checkpoint.json")
print("averaged", len(cks), "->", out)
