"""The distributed run's protocol without I/O: the wire codec and the agent's and coordinator's logic.

Nothing here imports zenoh or rerun or touches a socket, a session or the clock: the cores take
payload bytes and times in and return what to send (the model is h11). The Zenoh shells are
``agents/process.py`` and ``coordinator/world.py``.
"""
