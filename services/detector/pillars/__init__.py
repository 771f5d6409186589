"""A learned pillar-based person detector (pure PyTorch): BEV pillars, a small 2D backbone and a centre-heatmap head.

Importing this package does not import torch; the modules below do.
"""
