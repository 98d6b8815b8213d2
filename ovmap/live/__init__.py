"""Live mapping: a stream of posed RGB-D frames in, the instance map of everything seen so far.

- ``ovmap.live.mapper``: ``LiveMapper`` (the OV-MAP builder on a stream, with or without a prior
  cloud, growing the cloud and a TSDF mesh without one), and the scoring helpers ``carry_to``,
  ``gt_on``, ``observed_points``;
- ``ovmap.live.rerun_log``: the frames, masks, poses and growing map logged to rerun (``viz=``);
- ``ovmap.live.cli``: the ``ovmap-live`` command and its run folder (``LiveFolder``).
"""
