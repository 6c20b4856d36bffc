"""One module per pipeline stage. ``default_stages()`` is the DroneMotion DAG, in order:
the stage registry, and with the CLI the only importer of stage modules."""
from __future__ import annotations


def default_stages():
    from stages.caption_filter import CaptionFilter
    from stages.normalize import Normalize
    from stages.scrape import Scrape
    from stages.sfm import Sfm
    from stages.shot_split import ShotSplit
    from stages.ukf_score import UkfScore
    from stages.ukf_threshold import UkfThreshold

    return [Scrape(), ShotSplit(), CaptionFilter(), Sfm(), UkfScore(), UkfThreshold(), Normalize()]
