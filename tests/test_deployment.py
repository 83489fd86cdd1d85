"""The multi-host deployment (docker-compose.yml): Flower answers only with credentials the operator
sets, and the workers send the task events it shows, checked on a real worker and Redis."""

from __future__ import annotations

import re
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from app.queue import EXPORT_POLICY, make_celery
from app.settings import Settings
from tests.conftest import REDIS_URL, new_stack

COMPOSE = Path(__file__).resolve().parents[1] / "docker-compose.yml"
# Compose's "required" form: ${NAME:?message} stops `docker compose` when NAME is unset or empty.
REQUIRED = re.compile(r"^\$\{FLOWER_BASIC_AUTH:\?[^}]+\}$")


def test_flower_needs_basic_auth_from_the_environment_and_the_file_has_no_default() -> None:
    services = yaml.safe_load(COMPOSE.read_text())["services"]
    flower = services["flower"]
    auth = flower["environment"]["FLOWER_BASIC_AUTH"]
    assert REQUIRED.match(auth), auth  # no ${VAR:-default}, no literal user:password
    # Nothing else hands Flower credentials or switches its auth off.
    command = " ".join(flower["command"])
    assert "basic_auth" not in command and "basic-auth" not in command
    assert "FLOWER_UNAUTHENTICATED_API" not in flower["environment"]
    # Every published service but the API and Flower stays off the network.
    published = {name for name, s in services.items() if s.get("ports")}
    assert published == {"api", "flower"}


@pytest.mark.parametrize("broker", [REDIS_URL, "filesystem://"])
@pytest.mark.parametrize("sent", [False, True])
def test_task_events_are_on_except_on_the_filesystem_broker(
    broker: str, sent: bool, tmp_path: Path
) -> None:
    """The workers' events always (on Redis); the sender's task-sent event only when asked
    (COGRL_TASK_SENT_EVENTS): it is one more message on every send of a run."""
    settings = Settings(broker_url=broker, data_dir=tmp_path, task_sent_events=sent)
    conf = make_celery(settings).conf
    on = not broker.startswith("filesystem")
    assert conf.worker_send_task_events is on
    assert conf.task_send_sent_event is (on and sent)


@pytest.mark.e2e
def test_a_real_worker_sends_the_events_flower_shows(tmp_path: Path) -> None:
    """Flower listens on the broker's event exchange: a task sent there is seen sent (with
    COGRL_TASK_SENT_EVENTS), received, started and finished, as Flower's task list shows it."""
    with new_stack(tmp_path) as s:
        s.start_worker()
        settings = Settings(
            broker_url=s.env["BROKER_URL"], queue=s.env["COGRL_QUEUE"], task_sent_events=True
        )
        app = make_celery(settings)
        seen: list[dict[str, Any]] = []
        with app.connection_for_read() as conn:
            receiver = app.events.Receiver(conn, handlers={"*": seen.append})
            with receiver.consumer_context() as (connection, _, _):

                def drain_until(done: Any) -> None:
                    deadline = time.monotonic() + 60
                    while time.monotonic() < deadline and not done():
                        try:
                            connection.drain_events(timeout=1)
                        except TimeoutError:
                            pass

                # Events are broadcast (Redis pub/sub), and the subscription starts with the first
                # drain: the worker's heartbeat (every 2 s) shows it is live before the task goes.
                drain_until(lambda: any(e["type"] == "worker-heartbeat" for e in seen))
                task = app.send_task(EXPORT_POLICY, args=["0" * 32], queue=s.env["COGRL_QUEUE"])
                drain_until(
                    lambda: any(
                        e["type"] == "task-succeeded" and e.get("uuid") == task.id for e in seen
                    )
                )
        kinds = [e["type"] for e in seen if e.get("uuid") == task.id]
        # Every kind, in no set order: the sender's task-sent and the worker's events go out on
        # connections of their own, and a quick worker's task-received can arrive first.
        assert {"task-sent", "task-received", "task-started", "task-succeeded"} <= set(kinds), (
            kinds,
            s.log("worker"),
        )
        received = next(
            e for e in seen if e.get("uuid") == task.id and e["type"] == "task-received"
        )
        assert received["name"] == EXPORT_POLICY
