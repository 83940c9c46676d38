"""Experiments: sweeps over grids of trials, the paper's figures and report."""
