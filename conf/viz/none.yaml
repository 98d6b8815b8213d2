# No live viewer (ovmap-live viz=none): ovmap.live_viz.NullLogger, every call a no-op.
defaults:
  - /viz_none_schema@_here_
  - _self_
