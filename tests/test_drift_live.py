"""Drift alerts through the live service: one drifting plant among 100 stationary ones (all the
benchmark's mass-spring-damper at noise 0.05, each with its own parameters, all seeded: the
detector's verdicts on stationary plants do not depend on how samples fall into micro-batches),
streamed flat out
through real Zenoh sessions into a real `WyndaService` with its SQLite store. Exactly one
alert, for the right plant, then its ``cleared`` follow-up; both survive a restart."""

from __future__ import annotations

import threading
import time
from pathlib import Path

from _live import free_port, wait_until

from client import WyndaClient
from client.simulate import DriftScenario, Streamer, simulated_fleet
from schemas.messages import DriftAlert
from service import ServiceSettings, WyndaService


def test_one_drifting_plant_among_100_gets_one_alert_and_its_cleared_follow_up(
        tmp_path: Path) -> None:
    calm = simulated_fleet("drifting_msd", 100, seed=1, noise_std=0.05, id_prefix="calm",
                           drift=DriftScenario(t_change=2.5, relative={"k": 1.0}))
    [sick] = simulated_fleet("drifting_msd", 1, seed=2, noise_std=0.05, id_prefix="sick")
    assert sick.t_change == 2.5
    assert sick.physical_after is not None
    plants = [*calm[:50], sick, *calm[50:]]
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(listen=[endpoint], data_dir=tmp_path)
    alerts: list[DriftAlert] = []
    lock = threading.Lock()

    def keep(alert: DriftAlert) -> None:
        with lock:
            alerts.append(alert)

    with WyndaService(settings) as service, WyndaClient(endpoint, timeout=10.0) as client:
        client.wait_for_service()
        for plant in plants:
            client.register(plant.plant_id, plant.spec())
        client.subscribe_alerts("*", keep)
        time.sleep(0.3)  # the subscription reaches the router before the data
        report = Streamer(plants, batch=50).run(client, realtime=False)
        assert report.completed
        for plant in plants:
            client.wait_applied(plant.plant_id, timeout=60.0)

        def both() -> bool:
            with lock:
                return len(alerts) >= 2
        wait_until(both, "the alarm and its cleared follow-up", timeout=20.0)
        time.sleep(0.5)  # anything else would have arrived by now
        with lock:
            got = list(alerts)
        assert [(a.plant_id, a.cleared) for a in got] == [("sick-000", False),
                                                           ("sick-000", True)]
        alarm, cleared = got
        assert alarm.alert_id == cleared.alert_id
        assert 2.5 <= alarm.t <= 2.6  # within 100 ms of the change
        assert alarm.change_t is not None
        assert 2.45 <= alarm.change_t <= alarm.t
        # At the alarm (~20 ms in) the evidence is short: it names a term of the spring's
        # equation; once the estimate has settled, the stiffness is what moved most.
        assert alarm.changes
        assert all(change.term.startswith("x2':") for change in alarm.changes)
        assert cleared.changes[0].term == "x2':x1"
        assert alarm.action == "inflate"
        assert cleared.t > alarm.t
        k_after = -float(sick.theta_after[sick.term_names.index("x2':x1")])  # type: ignore[index]
        assert abs(-cleared.theta_now[cleared.changes[0].index] - k_after) < 5.0
        assert [a.alert_id for a in client.model("sick-000").alerts] == [alarm.alert_id] * 2
        assert client.model("calm-000").alerts == []
        assert service.stats().alerts_published == 2
    # The alert history is part of the stored state.
    with WyndaService(settings), WyndaClient(endpoint, timeout=10.0) as client:
        client.wait_for_service()
        restored = client.model("sick-000").alerts
        assert [(a.alert_id, a.cleared) for a in restored] == [(alarm.alert_id, False),
                                                                (alarm.alert_id, True)]
