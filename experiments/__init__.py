"""Robustness experiments: parameter sweeps over noise, delay, loss and compass error."""
