# The default recipe plus a horizon sweep at evaluation: success of every gate at h = 2, 4, 8 and unlimited.
# The heads are trained once, at memory.horizon; only the evaluation horizon varies.
defaults:
  - default
  - _self_

output_dir: outputs/horizon_sweep
eval:
  horizons: [2, 4, 8, null]           # entries; null = unlimited
