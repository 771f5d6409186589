"""The KITTI runner: the tracker on KITTI detections and the ``spbtrack eval kitti`` command.

KITTI I/O and the evaluation are the library :mod:`shared.kitti`.
"""
