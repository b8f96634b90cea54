# Sample configuration of the onboard service (`onboard run --config onboard.sample.yaml`).
# Every key is optional; the values shown are the built-in defaults, which fly the simulated
# bridge (`sim-bridge`) on this machine. Unknown keys and bad values are refused at start with
# the key path and the reason.

mission_id: default            # checkpoints and logs go to <logging.log_dir>/<mission_id>/

field:
  origin:                      # south-west corner of the search field
    lat_deg: -35.363261
    lon_deg: 149.16523
    alt_m: 584.0               # AMSL
  size_m: 200.0                # side of the square field, m (the search area)
  centre: null                 # {lat_deg, lon_deg, alt_m}: the field's centre instead; the
                               # origin is then derived from it

grid: {n: 28, headings: 36}    # belief cells per side; FOV headings (10 deg apart)

sensor:
  modality: fov                # fov (forward/aft antennas) or bearing (beam-steered)
  bearing: {sigma_deg: 10.0, bins: 36}
  fov: {p_front: 0.9, p_side: 0.5, p_back: 0.1, front_deg: 60.0, back_deg: 120.0}

filter:                        # docs/belief.md
  floor: 1.0e-6                # a reading's likelihood is floored at this times its maximum
  diffusion: 0.0               # prior mixed back in per reading (moving emitter)
  outside_prior: 0.2           # the emitter beyond the field (a ring of positions)
  absent_prior: 0.2            # no emitter the sensor model describes (uniform readings)
  outlier_weight: 0.05         # a reading is anything with this probability
  noise_levels: null           # the sensor may be this many times noisier (null: bearing
                               # [1, 1.5, 2, 3], FOV [1, 1.33])
  outside_band_m: null         # how far the outside ring reaches (null: half the field)
  warn_p: 0.5                  # p_outside or p_absent from which there is no estimate
  subdivision: 3               # squares per cell side
  squares: true                # readings as from each whole square, not its centre

fourier: {r2_order: 5, se2_order: 17}

maps:
  provider: network            # network (shipped CNNs) or exact; network falls back to exact,
  metric: mutual               # with a warning, when a checkpoint is missing or mismatched
                               # mutual, or fisher (bearing only)
  symmetry: d4                 # network maps averaged over the field's 8 symmetries (d4,
                               # 3-5x the inference time, flies better) or once (none)
planner:
  name: default                # default (best measured), ergodic, greedy or lawnmower
  replan_s: 1.0                # vehicle seconds between plans (measured best: every step)
area:                          # docs/area.md
  follow: false                # true: the grid is a window that zooms in on the belief and
                               # moves and grows toward the outside ring (the field stays the
                               # search area and the geofence)
  min_size_m: 40.0             # the smallest window (its squares: 40 / 84 = 0.48 m)
  max_size_m: null             # the largest (null: twice the field's side)
  every: 5                     # readings between two looks
  mass: 0.995                  # probability a zoomed window's squares must hold
  grow_p: 0.5                  # share on the outside ring at which the window doubles

mavlink:
  connection: tcp:127.0.0.1:5760   # e.g. udpin:127.0.0.1:14555 behind mavlink-router,
                                   # or /dev/ttyAMA0,921600 for a direct serial link
  system_id: 1                 # the vehicle's; the service is component 191
  any_system: false            # true: the first autopilot heard is the vehicle, whatever its id
  heartbeat_hz: 1.0
  position_hz: 10.0            # GLOBAL_POSITION_INT rate asked of the autopilot
  attitude_hz: 10.0
  signing_key_file: null       # 32-byte key file: MAVLink 2 signing on, unsigned rejected

radio:
  udp_listen: 127.0.0.1:14580  # local radio front end (JSON datagrams); "" for none
  mavlink_payload: true        # also accept DEBUG_VECT readings from the vehicle's system
  max_age_s: 5.0               # readings older than this behind the newest pose: rejected
  future_s: 1.0                # readings this far ahead of the newest pose: rejected
  pending_max: 64              # readings waiting for the pose after them
  min_interval_ms: 20          # readings of one source closer than this (their own time): dropped

rates:
  target_hz: 10.0
  feedback_hz: 1.0
  statustext_period_s: 10.0
  target_max_age_s: 0.3        # a target not sent within this (vehicle time) is dropped

safety:
  geofence_margin_m: 5.0       # targets are clamped into the field minus this margin
  altitude_m: 30.0             # search altitude above home
  min_altitude_m: 10.0
  max_altitude_m: 60.0
  stale_position_s: 1.0       # no position for this long: stop commanding, latch
  heartbeat_timeout_s: 3.0
  max_speed_mps: 50.0          # a position implying more is a glitch until the next ones agree
  health_timeout_s: 3.0        # estimator and GPS_RAW_INT reports older than this: no engaging

autonomy:                      # all off: the operator arms, takes off and selects GUIDED
  set_mode: false
  arm: false
  takeoff: false
  reengage_after_restart: false  # after a restart, wait for the operator to select GUIDED again

logging:
  log_dir: logs
  tlog: true                   # every message in and out, and every reading
  level: INFO
  checkpoint_period_s: 1.0     # wall seconds between atomic checkpoints (resume after a crash)
