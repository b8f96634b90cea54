# The paper's closed-world filter: the field's cells only, the configured noise, no outliers.
# `onboard evaluate-search --config reports/closed-world.yaml --scenario S` measures it.
filter:
  outside_prior: 0.0
  absent_prior: 0.0
  outlier_weight: 0.0
  noise_levels: [1.0]
  subdivision: 1
  squares: false
