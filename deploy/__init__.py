"""Deployment: compose files for containers and multi-host runs."""
