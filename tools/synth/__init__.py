"""A seeded procedural town and drives through it, written in the Oxford Radar RobotCar layout."""
