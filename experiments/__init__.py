"""The paper's experiments: multi-robot perception (section V) and simulated planning (section VI)."""
