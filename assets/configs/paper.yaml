# The paper's (and the authors' release's) training setup, for comparison with the project's defaults:
#   cmrl train --variant cmrl --config assets/configs/paper.yaml --out runs/paper-cmrl
# Every key below undoes one departure of the defaults; README "Training distribution" measures each.
scene:
  radius_range_m: null          # one Poisson radius, the nominal preset's 3.5 m (defaults: 2.0-4.0 m)
train:
  eval_protocol: training       # periodic evaluation in nominal layouts at 3.5 m only (defaults: 2.0-3.5 m)
  final_radius_range_m: null    # the final stage flies the same pool as stage 1 (defaults: 1.6-4.0 m)
  final_rows:                   # no rows of poles in the final pool (defaults: 30 % of the cylinders in half the scenes)
    fraction: 0.0
  memory_features: hidden       # the memory variants' actor sees h_t (defaults: [mu_t, z~_t], E20, E60)
  memory_swap: 0.0              # the final stage sees only its own memories (defaults: 30 % swapped, E22)
  calibrate:                    # the actor hears its memory as trained (defaults: a gain chosen, E28)
    gains: [1.0]
  final:
    select: last                # export the last actor (defaults: the best validation checkpoint)
  coverage:                     # stage 2 records the initial policy alone (defaults: noise, yaw, wall flights)
    noisy_fraction: 0.0
    yaw_fraction: 0.0
    wall_fraction: 0.0
represent:
  memory:
    carry_state: false          # LSTM windows from a zero state, as released (defaults: truncated BPTT)
