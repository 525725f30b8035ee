"""The agent process: a Zenoh adapter around the core's sensor and control law."""
