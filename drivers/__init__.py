"""Links between the autopilot and a vessel (MAVLink, CAN)."""
