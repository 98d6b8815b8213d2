# No live viewer (ovmap-live viz=none): ovmap.live.rerun_log.NullLogger, every call a no-op.
defaults:
  - /viz_none_schema@_here_
  - _self_
