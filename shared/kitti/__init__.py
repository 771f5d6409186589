"""The KITTI tracking dataset: label, detection and calibration I/O (:mod:`.io`), sequences with LiDAR frames
(:mod:`.sequence`), the 3D MOT evaluation of the AB3DMOT protocol (:mod:`.track_eval`) and detection metrics
(:mod:`.detect_eval`). Pure (numpy, scipy)."""
