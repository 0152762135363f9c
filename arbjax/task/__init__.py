"""The arbitration task above the environment: intent prediction, simulated users, the
arbitration env with s_t and Algorithm 2, its networks, and the assistance methods."""
