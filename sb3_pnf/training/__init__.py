"""Training support (layer L4): evaluation, callbacks and checkpoints of offline runs."""
