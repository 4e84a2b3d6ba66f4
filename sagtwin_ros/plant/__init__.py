"""The simulated real process: mechanistic SAG mill, DCS loops, disturbances, sensors, historian."""
