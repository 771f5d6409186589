# Example site: one building floor with two overlapping QT128 sensors, a zone and two counting lines.
# Poses map sensor coordinates to the site frame: R = Rz(yaw) Ry(pitch) Rx(roll), floor at z = 0.
site: hq
timezone: Europe/Berlin
sensors:
  - id: lidar-north
    model: qt128
    clock: host
    source: {kind: udp, bind_host: 0.0.0.0, port: 2368, source_ip: 192.168.1.201}
    pose: {position_m: [4.0, 9.0, 2.8], rotation_deg: [0.0, 20.0, -90.0]}
  - id: lidar-south
    model: qt128
    clock: host
    source: {kind: udp, bind_host: 0.0.0.0, port: 2369, source_ip: 192.168.1.202}
    pose: {position_m: [4.0, 1.0, 2.8], rotation_deg: [0.0, 20.0, 90.0]}
zones:
  - id: lobby
    polygon: [[0.0, 0.0], [8.0, 0.0], [8.0, 10.0], [0.0, 10.0]]
    limit: 40
lines:
  - {id: door-east, a: [8.0, 3.0], b: [8.0, 5.0]}
  - {id: door-west, a: [0.0, 5.0], b: [0.0, 3.0]}
