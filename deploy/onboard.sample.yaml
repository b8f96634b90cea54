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
  modality: fov                # fov (forward/aft antennas), bearing (beam-steered) or rssi
                               # (an omnidirectional antenna's received strength)
  bearing:
    sigma_deg: 10.0
    bins: 36
    offset_deg: 0.0              # a known heading error: a reading is the true bearing + this
    heading_offsets_deg: [0.0]   # the heading's possible further errors, each carried by the
                                 # filter (e.g. [-10, -5, 0, 5, 10] for an uncalibrated compass)
  fov: {p_front: 0.9, p_side: 0.5, p_back: 0.1, front_deg: 60.0, back_deg: 120.0}
  rssi:                        # z = P0 - 10 n log10(max(d, d_min_m)) + N(0, sigma_db^2), dBm
    sigma_db: 4.0
    path_loss_exponent: 2.0    # n
    d_min_m: 1.0
    z_min_dbm: -130.0          # readings outside [z_min_dbm, z_max_dbm] are rejected
    z_max_dbm: -10.0
    p0_min_dbm: -60.0          # the transmit power P0 (dBm at 1 m) is unknown: uniform over
    p0_max_dbm: -10.0          # p0_levels levels of this range, learnt by the filter
    p0_levels: 11
    p0_dbm: null               # a known transmit power instead (one level)
    true_p0_dbm: null          # simulation only: the simulated emitter's (null: mid-range)
    bins: 30                   # received-strength bins of the information map

filter:                        # docs/belief.md
  floor: 1.0e-6                # a reading's likelihood is floored at this times its maximum
  diffusion: 0.0               # prior mixed back in per reading (moving emitter)
  outside_prior: 0.2           # the emitter beyond the field (a ring of positions)
  absent_prior: 0.2            # no emitter the sensor model describes (uniform readings)
  outlier_weight: 0.05         # a reading is anything with this probability
  noise_levels: null           # the sensor may be this many times noisier (null: bearing
                               # [1, 1.5, 2, 3], FOV [1, 1.33], RSSI [1, 1.5, 2])
  noise_weights: null          # each level's prior weight (null: alike; with the default
                               # levels, FOV [0.8, 0.2])
  outside_band_m: null         # how far the outside ring reaches (null: half the field)
  warn_p: 0.5                  # p_outside or p_absent from which there is no estimate
  fix_p: 0.01                  # an estimate needs p_outside + p_absent at most this
  subdivision: 3               # squares per cell side
  squares: true                # readings as from each whole square, not its centre
  position_sigma_m: null       # the vehicle's position error in the 90 % disc, m an axis
                               # (null: the autopilot's GPS_RAW_INT h_acc; 0: none)

fourier: {r2_order: 5, se2_order: 17}

maps:
  provider: network            # network (shipped CNNs) or exact; network falls back to exact,
  metric: mutual               # with a warning, when a checkpoint is missing or mismatched
                               # mutual, or fisher (bearing only); RSSI has no
                               # networks: its maps are exact whatever the provider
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
  system_id: 1                 # the vehicle's
  component_id: 191            # the service's; 192-194 beside mavros (docs/gcs.md)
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
  channel: null                # the channel searched (kHz or tag id); null: the first heard
  max_channels: 8              # one belief per channel heard, at most this many
  timesync_period_s: 1.0       # TIMESYNC round trips: the companion clock (docs/radios.md)
  inputs: []                   # front ends, e.g. (docs/radios.md):
  #  - {kind: kraken_http, url: "http://127.0.0.1:8081/DOA_value.html", array_offset_deg: 0.0,
  #     min_confidence: 5.0, clock: companion}
  #  - {kind: named_value_float, name: RSSI, quantity: rssi_dbm}

rates:
  target_hz: 10.0
  feedback_hz: 1.0
  statustext_period_s: 10.0
  target_max_age_s: 0.3        # a target not sent within this (vehicle time) is dropped
  radio_silence_s: 10.0        # no reading applied for this long: a WARNING to the GCS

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

web:
  listen: 127.0.0.1:8090       # the live view (docs/gcs.md); "" for none

logging:
  log_dir: logs
  tlog: true                   # every message in and out, and every reading
  level: INFO
  checkpoint_period_s: 1.0     # wall seconds between atomic checkpoints (resume after a crash)
