"""Sensor pose calibration from recordings of the static scene: the floor fit (:mod:`.floor`) and the
alignment of overlapping sensors (:mod:`.align`). Pure (numpy, scipy)."""
