"""Rerun adapter: recordings of runs, the default blueprint, and paper-style figures."""
