"""Torch models (DeLaN, HNN, FF-NN, system identification), losses, training and metrics."""
