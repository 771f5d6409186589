"""KITTI tracking I/O, the KITTI 3D MOT evaluator and the ``spbtrack eval kitti`` command."""
