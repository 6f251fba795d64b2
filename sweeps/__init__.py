"""Sweeps: replay grids (streams × methods × trials × settings) run as Ray tasks, a result store keyed by each
cell's inputs, the aggregated report, and presets chosen from a sweep (`proxytta tune`).

Imports run one way: sweeps → edge_runtime → adapters. A cell is one trial of one method on one stream, computed
by edge_runtime.replay.replay itself, so a cell gives exactly the figures of the equivalent `proxytta replay`."""
