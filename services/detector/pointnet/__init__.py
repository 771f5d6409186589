"""The ``geometric+pointnet`` detector: the geometric detector's person boxes re-scored by a small learned point
classifier (PointNet-style, pure PyTorch) that looks at the points in and around each box.

Importing this package does not import torch; :mod:`.model`, :mod:`.backend` and :mod:`.train` do.
"""
