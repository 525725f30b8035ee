"""The coordinator process (ground truth), the router and the local launcher (Zenoh adapters)."""
