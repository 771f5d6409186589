# Domain randomisation of `spbtrack train-detector` (use with --domain-randomise for the sensor heights, tilts and
# fitted noise of the rendered sources): other sensors' beam patterns, intensity shifts, point dropout and
# unlabelled clutter on the floor. See services/detector/pillars/data.py (AugmentConfig) and the model card.
augment:
  beam_patterns: [hdl64, xt32, qt64]
  beam_pattern_probability: 0.6
  intensity_scale_range: [0.3, 1.5]
  intensity_shift_range: [-10.0, 10.0]
  dropout_range: [0.0, 0.5]
  clutter_max: 8
