"""Warp kernels and thin launchers: batched DeLaN/HNN dynamics, RK4 rollouts, gradients (bottom layer)."""
