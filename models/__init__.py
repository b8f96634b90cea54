"""Neural information-map networks: definitions, data generation, training, shipped weights."""
