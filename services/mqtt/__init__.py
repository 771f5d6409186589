"""The MQTT bridge: a site's occupancy, line counts, events and (optionally) tracks as JSON on MQTT topics."""
