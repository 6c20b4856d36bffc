"""One module per pipeline stage. ``default_stages()`` is the DroneMotion DAG, in order."""
from __future__ import annotations


def default_stages():
    from stages.caption_filter import CaptionFilter
    from stages.normalize import Normalize
    from stages.scrape import Scrape
    from stages.sfm import Sfm
    from stages.shot_split import ShotSplit
    from stages.ukf_threshold import UkfThreshold

    return [Scrape(), ShotSplit(), CaptionFilter(), Sfm(), UkfThreshold(), Normalize()]
