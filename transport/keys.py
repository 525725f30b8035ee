"""Key expressions of one distributed run, all under ``formation/<run_id>/``.

Every key a run uses is built here (``docs/protocol.md`` lists them), so two runs sharing a
router never see each other's data. Agent ids are the spec's positive integers.

======================================  ======================  =====================================
key expression                          kind                    who writes / who reads
======================================  ======================  =====================================
``formation/<run>/truth/<i>``           put                     coordinator -> agent ``i`` (and the recorder)
``formation/<run>/agent/<i>/position``  put, every tick          agent ``i`` -> its neighbours
                                        queryable (``?tick=K``) agent ``i`` answers recovery queries
``formation/<run>/agent/<i>/command``   put                     agent ``i`` -> coordinator
``formation/<run>/agent/<i>/report``    put                     agent ``i`` -> coordinator (at the end)
``formation/<run>/agent/<i>/telemetry`` put, batched            agent ``i`` -> the recorder
``formation/<run>/control``             put                     coordinator -> every agent
``formation/<run>/events``              put                     coordinator -> the recorder (the run's log)
``formation/<run>/world``               put, batched            coordinator -> the recorder, formation ros2
``formation/<run>/recorder/flush``      queryable               the recorder answers the coordinator at the end
``formation/<run>/alive/coordinator``   liveliness token        coordinator
``formation/<run>/alive/agent/<i>``     liveliness token        agent ``i`` (once it is ready)
``formation/<run>/alive/recorder``      liveliness token        the recorder
``formation/_router/<zid>``             liveliness token        every ``formation router``
======================================  ======================  =====================================
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from formation.errors import UsageError

#: Root chunk of every key expression of the project.
ROOT = "formation"
#: Run id used by the piece commands when ``--run-id`` is not given.
DEFAULT_RUN_ID = "default"
#: A run id is one key chunk: letters, digits, ``_ . -``; it starts with a letter or digit.
RUN_ID_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$")
#: Liveliness prefix of the routers (not a valid run id: it starts with ``_``).
ROUTER_PREFIX = f"{ROOT}/_router"


def check_run_id(run_id: str, flag: str = "--run-id") -> str:
    """Return ``run_id`` if it is a valid single key chunk, else raise :class:`UsageError`."""
    if not RUN_ID_PATTERN.match(run_id):
        raise UsageError(
            f"{flag}: expected 1-64 characters from A-Z a-z 0-9 _ . - starting with a letter or digit, got {run_id!r}"
        )
    return run_id


@dataclass(frozen=True)
class KeySpace:
    """The key expressions of run ``run_id`` (validated on construction)."""

    run_id: str

    def __post_init__(self) -> None:
        check_run_id(self.run_id)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.run_id}"

    def truth(self, agent_id: int) -> str:
        """The truth feed of one agent: its own world position at a tick (coordinator puts)."""
        return f"{self.prefix}/truth/{agent_id}"

    def position(self, agent_id: int) -> str:
        """Where an agent puts its position every tick; also its queryable (selector ``?tick=K``)
        that answers recovery queries from its history."""
        return f"{self.prefix}/agent/{agent_id}/position"

    def telemetry(self, agent_id: int) -> str:
        """Where an agent puts its batched own-frame view (for the recorder)."""
        return f"{self.prefix}/agent/{agent_id}/telemetry"

    @property
    def all_telemetry(self) -> str:
        return f"{self.prefix}/agent/*/telemetry"

    @property
    def events(self) -> str:
        """The run's log lines (coordinator -> recorder)."""
        return f"{self.prefix}/events"

    @property
    def world(self) -> str:
        """Batches of world truth (coordinator -> recorder)."""
        return f"{self.prefix}/world"

    @property
    def recorder_flush(self) -> str:
        """The recorder's queryable: write everything, then answer with what was recorded."""
        return f"{self.prefix}/recorder/flush"

    @property
    def alive_recorder(self) -> str:
        return f"{self.prefix}/alive/recorder"

    def command(self, agent_id: int) -> str:
        """Where an agent puts its local-frame velocity command."""
        return f"{self.prefix}/agent/{agent_id}/command"

    @property
    def all_commands(self) -> str:
        return f"{self.prefix}/agent/*/command"

    def report(self, agent_id: int) -> str:
        """Where an agent puts its end-of-run report (statistics, counters, pid)."""
        return f"{self.prefix}/agent/{agent_id}/report"

    @property
    def all_reports(self) -> str:
        return f"{self.prefix}/agent/*/report"

    @property
    def control(self) -> str:
        """Run control messages from the coordinator (end, abort, agent lost)."""
        return f"{self.prefix}/control"

    @property
    def alive_coordinator(self) -> str:
        return f"{self.prefix}/alive/coordinator"

    def alive_agent(self, agent_id: int) -> str:
        return f"{self.prefix}/alive/agent/{agent_id}"

    @property
    def alive_agents(self) -> str:
        return f"{self.prefix}/alive/agent/*"

    def agent_of(self, key: str, kind: str) -> int | None:
        """The agent id in ``key`` if it is ``<prefix>/agent/<i>/<kind>``, else ``None``."""
        head = f"{self.prefix}/agent/"
        tail = f"/{kind}"
        if not (key.startswith(head) and key.endswith(tail)):
            return None
        return _positive_int(key[len(head): len(key) - len(tail)])

    def alive_agent_of(self, key: str) -> int | None:
        """The agent id of a liveliness key ``<prefix>/alive/agent/<i>``, else ``None``."""
        head = f"{self.prefix}/alive/agent/"
        return _positive_int(key[len(head):]) if key.startswith(head) else None


def _positive_int(text: str) -> int | None:
    if not text.isdigit() or len(text) > 9:
        return None
    value = int(text)
    return value if value > 0 else None
