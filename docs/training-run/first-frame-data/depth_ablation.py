"""Research ablation (session 17): the committed pick flown with its depth stand-in emptied of
structure. Each frame's rendered inverse-depth map is replaced by its own mean, so the level of
nearness is kept but where things are is gone; the images (tiny backbone) are unchanged. Flown
ramped at 0.5 on the confirmation starts (scenes 44-54), paired later with confirm.sh's episodes.
python depth_ablation.py SET TAG"""
import sys

import numpy as np

sys.path.insert(0, "/work/main")
from app.sim_commands import foresight_spec
from dataset.images import depth_map
from sim.evaluate import EvalConfig, evaluate, register_policy
from train.infer import LearnedPolicy

CKPT = "/work/main/docs/training-run/first-frame-data/checkpoints/dvgformer-w2C-step600@0.5"


class FlatDepthPolicy(LearnedPolicy):
    def _depth(self, observation):
        d = depth_map(observation["depth"])
        return np.full_like(d, float(d.mean()))


def flat_depth_factory(arg):
    path, blend = foresight_spec(arg)
    return FlatDepthPolicy.from_checkpoint(path, kind="dvgformer", foresight=blend, ramp=True)


register_policy("dvgformer-foresight-ramp-flatdepth", flat_depth_factory)
start_set, tag = sys.argv[1], sys.argv[2]
config = EvalConfig(scenes=11, starts=10, scene_offset=44, seconds=10.0, resolution="168x294", jobs=1, batch=5,
                    plots=False, start_set=start_set, constant=False)
evaluate([f"ftC600-flatdepth=dvgformer-foresight-ramp-flatdepth:{CKPT}"], config,
         out_dir=f"/work/r17/confirm-flat-{tag}", progress=False)
