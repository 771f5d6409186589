"""The scene simulator's pure rendering core: QT128 beam geometry, scenes, walking people, ray casting and the
measurement model. ``spbtrack simulate`` (services/simulator) and the pillar detector's training data
(services/detector/pillars/data.py) both build on it."""
