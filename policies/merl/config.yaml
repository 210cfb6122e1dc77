scene:
  preset: nominal
  radius_m: null
  radius_range_m:
  - 2.0
  - 4.0
  pool_size: 128
  max_attempts: 50
  randomize_endpoints: true
  stall_start:
    fraction: 0.0
    standoff_range_m:
    - 1.0
    - 2.5
    goal_range_m:
    - 2.5
    - 8.0
arena:
  room_min_m:
  - -10.0
  - -2.0
  - 0.0
  room_max_m:
  - 10.0
  - 38.0
  - 6.0
  obstacle_min_m:
  - -10.0
  - 3.0
  obstacle_max_m:
  - 10.0
  - 33.0
  start_min_m:
  - -8.0
  - 0.0
  - 3.0
  start_max_m:
  - 8.0
  - 2.6
  - 3.0
  goal_min_m:
  - -8.0
  - 27.4
  - 3.0
  goal_max_m:
  - 8.0
  - 30.0
  - 4.0
  min_altitude_m: 0.4
  endpoint_clearance_m: 1.5
  min_gap_m: 1.0
  path_grid_m: 0.1
camera:
  profile: cpu
  width_px: 64
  height_px: 64
  hfov_deg: 70.0
  max_range_m: 10.0
  sampling: footprint
  noise:
    enabled: false
    sigma_base_m: 0.005
    sigma_quadratic_per_m: 0.002
    dropout_prob: 0.01
airframe:
  body_radius_m: 0.15
  mass_kg: 0.72
  motor_time_constant_s: 0.05
  max_jerk_mps3: 20.0
dynamics:
  control_hz: 10.0
  substeps: 10
  accel_limit_mps2:
  - 4.0
  - 4.0
  - 1.0
  yaw_rate_limit_radps: 0.6
  lag_time_constant_range_s:
  - 0.1
  - 0.1
  gravity_mps2: 9.81
  max_speed_mps: 50.0
reward:
  r_arrive: 0.0
  r_collision: -10.0
  r_exceed: -10.0
  lambda_d: -0.01
  lambda_z: -0.002
  lambda_v: -0.001
  lambda_dir: -0.003
  lambda_ang: -0.005
  lambda_lat: -0.0005
  v_max_mps: 3.0
  min_log_distance_m: 0.05
  distance_floor_m: null
  approach_decel_mps2: 0.0
  approach_speed_mps: 1.0
  lambda_approach: -0.01
episode:
  arrive_radius_m: 0.4
  max_episode_s: 100.0
represent:
  ca:
    d_uav_m: 0.3
    canny_low: 30
    canny_high: 50
    min_jump_ratio: 0.1
    snap_radius_px: 2
  vae:
    learning_rate: 0.001
    batch_size: 64
    max_epochs: 40
    time_budget_s: 720.0
    patience: 3
    latent_dim: 64
    lambda_kl: 1.0
    val_fraction: 0.1
  memory:
    learning_rate: 0.001
    batch_size: 32
    max_epochs: 40
    time_budget_s: 720.0
    patience: 3
    hidden_dim: 256
    horizon_steps: 10
    sequence_length: 32
    carry_state: true
    thin_weight: 0.0
    thin_width_px: 5
    thin_step: 0.05
    scan_bins: 0
    scan_weight: 50.0
    latent_weight: 0.0
    ego_motion: false
train:
  ppo:
    actor_hidden_dims:
    - 256
    - 256
    critic_hidden_dims:
    - 512
    - 512
    activation: relu
    init_std: 0.6065306597126334
    obs_normalization: true
    num_steps_per_env: 24
    num_learning_epochs: 5
    num_mini_batches: 4
    clip_param: 0.2
    gamma: 0.99
    lam: 0.95
    value_loss_coef: 1.0
    entropy_coef: 0.005
    learning_rate: 0.0003
    schedule: adaptive
    desired_kl: 0.01
    max_grad_norm: 0.5
  initial:
    max_iterations: 150
    stop_success: 0.8
    eval_every: 25
    checkpoint_every: 10
    select: last
  collect_episodes: 200
  collect_envs: 64
  coverage:
    noisy_fraction: 0.3
    action_noise_std: 0.3
    yaw_fraction: 0.2
    yaw_offset_max_deg: 60.0
    wall_fraction: 0.2
    wall_band_m:
    - 7.5
    - 9.3
    pool: stage
  final:
    max_iterations: 500
    stop_success: null
    eval_every: 25
    checkpoint_every: 10
    select: best
  final_radius_range_m:
  - 1.6
  - 4.0
  final_rows:
    fraction: 0.3
    scene_share: 0.5
    length_range_m:
    - 1.0
    - 5.0
    gap_range_m:
    - 0.05
    - 0.2
    min_poles: 3
    goal_fraction: 0.0
    goal_margin_m: 3.0
  final_endpoint_clearance_m: null
  final_stall_start: null
  eval_seed: 10000
  memory_features: latent_now
  memory_swap: 0.3
  memory_hold: 0.0
  memory_gain_range: null
  calibrate:
    gains:
    - 1.0
    - 0.75
    - 0.5
    - 0.25
    - 0.0
    repetitions: 4
    flights: 250
    seed: 20000
    z: 2.0
  refit:
    source: null
    episodes: 600
    lr_scale: 0.3
  eval_protocol: validation
deploy:
  max_speed_mps: 4.0
  max_jerk_mps3: 40.0
  max_yaw_accel_radps2: 12.0
  max_yaw_jerk_radps3: 500.0
  setpoint_hz: 100.0
  command_timeout_s: 0.3
  stale_depth_s: 0.3
  stale_odom_s: 0.2
num_envs: 512
seed: 0
