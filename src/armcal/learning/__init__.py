"""The residual networks of the paper: joint encoding, position / orientation branches, training."""
