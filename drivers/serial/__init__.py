"""Serial devices through pyserial: the camera trigger controller and an NMEA 0183 GPS."""
