"""The contract every service shares: messages, key expressions, rig configuration, sessions, geometry."""
