"""Multi-object tracking metrics independent of any dataset: CLEAR-MOT (:mod:`.clear`) and HOTA (:mod:`.hota`)."""
