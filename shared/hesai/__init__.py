"""The Hesai LiDAR protocol: packet layouts per model, calibration files, CRC, the batch decoder and pcap I/O.

Pure (numpy only, no transport): the ingestor decodes live and recorded packets with it, the simulator encodes
packets a real decoder accepts, and calibration reads recordings through it.

:data:`MODELS` is the one table of supported sensor models: configs, command-line choices and the decoder take
the names from it. Its entries are imported on first use, so asking for the names costs no numpy import.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from shared.registry import Registry

if TYPE_CHECKING:
    from shared.hesai.models import ModelSpec

#: Supported Hesai models by key (the ``model`` of a sensor config). To add one, see docs/architecture.md.
MODELS: Registry[ModelSpec] = Registry("Hesai model")
MODELS.register("qt128", "shared.hesai.models:QT128")
MODELS.register("xt32", "shared.hesai.models:XT32")
MODELS.register("qt64", "shared.hesai.models:QT64")
