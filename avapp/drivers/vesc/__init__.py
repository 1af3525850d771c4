"""The VESC motor controller over USB serial: protocol (pure), link (the port), driver (the devices)."""
