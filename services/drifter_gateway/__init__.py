"""Land unit AIS drifter gateway: NMEA sources, decoding, validation, raw log."""
