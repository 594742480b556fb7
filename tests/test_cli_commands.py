"""The operator's commands (`wynda models|model|watch|stats`) against a live service: a real
`WyndaService` on a free loopback port, the command run in-process through `wynda.cli.main`."""

from __future__ import annotations

import json
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh
from _live import free_port, wait_until

from client import WyndaClient
from client.systems import get_system
from schemas.messages import ModelSnapshot, PlantSpec, PublishSettings, ServiceStats
from service import ServiceSettings, WyndaService
from wynda.cli import build_parser, main

COMMANDS = sorted(build_parser()._subparsers._group_actions[0].choices)  # type: ignore[union-attr]


@pytest.fixture(scope="module")
def endpoint(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ServiceSettings(listen=[endpoint], data_dir=tmp_path_factory.mktemp("data"))
    with WyndaService(settings), WyndaClient(endpoint) as c:
        c.wait_for_service()
        traj = get_system("lorenz").simulate(n_steps=3000, seed=5)
        c.register("cli-lorenz", PlantSpec(library=traj.library, dt=traj.dt))
        c.publish_batch("cli-lorenz", traj.y)
        c.register("cli-tiny", PlantSpec(n_states=1, n_params=1, dt=0.1,
                                          publish=PublishSettings(every=1, max_rate_hz=None)))
        wait_until(lambda: c.model("cli-lorenz").last_seq == 2999, "the Lorenz plant")
        yield endpoint


def test_every_command_has_help(capsys: pytest.CaptureFixture[str]) -> None:
    assert {"serve", "demo", "simulate", "models", "model", "watch", "stats", "plot"} <= set(
        COMMANDS)
    for command in COMMANDS:
        assert main([command, "--help"]) == 0
        out = capsys.readouterr().out
        assert out.startswith(f"usage: wynda {command}"), command


def test_models_table_and_json(endpoint: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["models", "--connect", endpoint]) == 0
    out = capsys.readouterr().out
    lines = {line.split()[0]: line.split() for line in out.splitlines()[2:] if line.strip()}
    assert lines["cli-lorenz"][1:5] == ["3×30", "0", "2999", "3000"]
    assert "cli-tiny" in lines
    assert main(["models", "cli-l*", "--json", "--connect", endpoint]) == 0
    data = json.loads(capsys.readouterr().out)
    assert [ModelSnapshot.model_validate(d).plant_id for d in data] == ["cli-lorenz"]


def test_model_prints_parameters_and_equations(endpoint: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "cli-lorenz", "--threshold", "0.5", "--connect", endpoint]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines()
            if line.startswith("x")}
    assert abs(float(rows["x1':x1"][1]) + 10.0) < 0.05  # σ = 10
    assert abs(float(rows["x2':x1"][1]) - 28.0) < 0.05  # ρ = 28
    assert rows["x1':x1"][2] == "±"
    assert "x1*x3" in out
    assert "equations" in out
    assert any(line.strip().startswith("x3' =") for line in out.splitlines())
    assert main(["model", "cli-lorenz", "--json", "--connect", endpoint]) == 0
    snapshot = ModelSnapshot.model_validate(json.loads(capsys.readouterr().out))
    assert snapshot.last_seq == 2999


def test_model_of_an_unknown_plant_fails_clearly(endpoint: str,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["model", "cli-nobody", "--connect", endpoint]) == 1
    err = capsys.readouterr().err
    assert "unknown_plant" in err
    assert "cli-nobody" in err


def test_stats_table_and_json(endpoint: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["stats", "--connect", endpoint]) == 0
    out = capsys.readouterr().out
    assert "samples applied" in out
    assert main(["stats", "--json", "--connect", endpoint]) == 0
    [stats] = [ServiceStats.model_validate(d) for d in json.loads(capsys.readouterr().out)]
    assert stats.plants >= 2
    assert stats.samples_applied >= 3000


def test_watch_prints_params_as_they_come(endpoint: str,
                                          capsys: pytest.CaptureFixture[str]) -> None:
    stop = threading.Event()

    def device() -> None:
        with WyndaClient(endpoint) as c:
            while not stop.wait(0.05):
                c.publish("cli-tiny", [1.0], psi=[[0.1]])

    thread = threading.Thread(target=device)
    thread.start()
    try:
        assert main(["watch", "cli-tiny", "--params", "--count", "3", "--duration", "20",
                     "--json", "--connect", endpoint]) == 0
    finally:
        stop.set()
        thread.join()
    lines = [json.loads(line) for line in capsys.readouterr().out.splitlines()]
    assert len(lines) == 3
    assert all(line["kind"] == "params" for line in lines)
    seqs = [line["message"]["seq"] for line in lines]
    assert seqs == sorted(seqs)
    assert all(line["message"]["plant_id"] == "cli-tiny" for line in lines)


def test_watch_stops_after_its_duration(endpoint: str, capsys: pytest.CaptureFixture[str]
                                        ) -> None:
    assert main(["watch", "cli-none-*", "--duration", "0.5", "--connect", endpoint]) == 0
    assert capsys.readouterr().out == ""


def test_an_unreachable_service_is_exit_1(capsys: pytest.CaptureFixture[str]) -> None:
    port = free_port()
    code = main(["stats", "--connect", f"tcp/127.0.0.1:{port}", "--timeout", "0.3"])
    assert code == 1
    err = capsys.readouterr().err
    assert err.startswith("wynda: error: cannot open a Zenoh session")
    assert str(port) in err


def test_simulate_records_and_plot_draws_the_recording(endpoint: str, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    recording = tmp_path / "run.jsonl"
    assert main(["simulate", "lotka_volterra", "--plants", "2", "--duration", "5", "--fast",
                 "--record", str(recording), "--json", "--connect", endpoint]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["plants"] == 2
    assert summary["samples"] == 2 * 500
    assert summary["plant_ids"] == ["lotka-volterra-000", "lotka-volterra-001"]
    with WyndaClient(endpoint) as c:
        for plant_id in summary["plant_ids"]:
            assert c.wait_applied(plant_id).last_seq == 499
    assert recording.stat().st_size > 0
    out = tmp_path / "lv.png"
    assert main(["plot", "lotka-volterra-001", "--recording", str(recording), "--out",
                 str(out)]) == 0
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert out.stat().st_size > 10_000
    assert main(["plot", "nobody", "--recording", str(recording)]) == 1
    assert "has no updates of 'nobody'" in capsys.readouterr().err


def test_plot_live(endpoint: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    stop = threading.Event()

    def device() -> None:
        with WyndaClient(endpoint) as c:
            while not stop.wait(0.02):
                c.publish("cli-tiny", [1.0], psi=[[0.1]])

    thread = threading.Thread(target=device)
    thread.start()
    out = tmp_path / "tiny.png"
    try:
        assert main(["plot", "cli-tiny", "--duration", "1.5", "--out", str(out),
                     "--connect", endpoint]) == 0
    finally:
        stop.set()
        thread.join()
    assert "updates)" in capsys.readouterr().out
    assert out.stat().st_size > 10_000


def test_simulate_refuses_half_a_drift(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["simulate", "msd", "--drift-at", "1.0"]) == 2
    assert "--drift-at and --drift go together" in capsys.readouterr().err


def test_simulating_the_same_plants_again_starts_a_new_epoch(
        endpoint: str, capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["simulate", "lotka_volterra", "--plants", "1", "--duration", "2", "--fast",
            "--id-prefix", "again", "--json", "--connect", endpoint]
    assert main(argv) == 0
    assert main(argv) == 0  # the trajectory starts over at t = 0: the plant is reset
    capsys.readouterr()
    with WyndaClient(endpoint) as c:
        model = c.wait_applied("again-000")
    assert model.epoch == 1
    assert model.last_seq == 399  # seq numbering goes on across epochs
    assert model.duplicates == 0


@pytest.mark.parametrize(("argv", "code", "message"), [
    (["models", "--connect", "foo"], 2, "connect: expected a valid Zenoh endpoint"),
    (["models", "--timeout", "0"], 2, "timeout: expected seconds"),
    (["plot", "x", "--recording", "/nonexistent/rec.jsonl"], 1, "No such file"),
    (["simulate", "msd", "--record", "/nonexistent/dir/r.jsonl"], 2, "is not a directory"),
])
def test_bad_arguments_are_reported_not_raised(argv: list[str], code: int, message: str,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == code
    err = capsys.readouterr().err
    assert err.startswith("wynda: error:")
    assert message in err


def test_models_without_a_service_is_an_error_not_an_empty_fleet(
        capsys: pytest.CaptureFixture[str]) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.Config()
    router.insert_json5("mode", '"router"')
    router.insert_json5("listen/endpoints", json.dumps([endpoint]))
    router.insert_json5("scouting/multicast/enabled", "false")
    with zenoh.open(router):
        assert main(["models", "--connect", endpoint, "--timeout", "0.5"]) == 1
    assert "no wynda service answered" in capsys.readouterr().err
