"""Procedural environments with exact geometry, rendered as NeRF-synthetic data sets.

    .venv/bin/python -m tools.synth floor --out data/synth/floor [--seed 0] [--size 200]

Outside the served package on purpose: the service never imports it (tests/test_architecture.py).
"""
