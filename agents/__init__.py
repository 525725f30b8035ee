"""The agent process: a Zenoh adapter around the core's sensor and control law."""

from formation.native import package_path as _package_path

__path__ = _package_path(__name__, __path__)  # the compiled overlay first, when built from these sources
