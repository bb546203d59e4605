"""The `delan` command line and the paper's experiments (top layer)."""
