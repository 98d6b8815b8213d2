"""The released SAM3D (Pointcept/SegmentAnything3D) beside experiment=baseline_sam3d.

Being written (issue 27, item 4, SAM3D part).
"""
