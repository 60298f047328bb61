"""Training: ``config`` (torch-free: the CLI builds its parser from it) and ``trainer`` plus
``checkpoints`` (torch)."""
