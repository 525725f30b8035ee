"""Zenoh plumbing shared by the agents and the coordinator: sessions, key expressions, payloads."""
