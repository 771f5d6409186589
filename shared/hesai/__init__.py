"""The Hesai LiDAR protocol: packet layouts per model, calibration files, CRC, the batch decoder and pcap I/O.

Pure (numpy only, no transport): the ingestor decodes live and recorded packets with it, the simulator encodes
packets a real decoder accepts, and calibration reads recordings through it.
"""
