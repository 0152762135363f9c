"""The Baxter arm read off its MJCF: forward kinematics, Jacobian, DLS control, IK, and the
segment geometry of whole-arm collisions."""
