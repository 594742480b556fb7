"""Figures (client.plots): a Recording of real observer output round-trips through its JSON
lines file, and every plot writes a valid, non-trivial PNG."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from matplotlib.image import imread

from client.plots import (
    Recording,
    plot_convergence,
    plot_drift,
    plot_plant,
    plot_throughput,
)
from client.simulate import SimulatedPlant, simulated_fleet
from schemas import codec
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.messages import DriftAlert, ParamUpdate, TermChange
from service._fleet import observer_from_spec

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def record(recording: Recording, plant: SimulatedPlant, every: int = 20) -> None:
    """Run the plant through the service's observer; record every `every`-th step."""
    spec = plant.spec()
    traj = plant.trajectory
    u = traj.u if traj.u.shape[1] else None
    assert spec.library is not None
    Psi = spec.library.psi_batch(traj.y, u, dt=spec.dt)
    h = observer_from_spec(spec, x0=traj.y[0]).run(traj.y, Psi)
    for k in range(every - 1, traj.n_steps, every):
        recording.add_param(ParamUpdate(
            plant_id=plant.plant_id, epoch=0, seq=k, t=float(traj.t[k]), theta=h.theta_hat[k],
            theta_std=h.theta_std[k], x_hat=h.x_hat[k], innovation=h.innovations[k],
            nis=float(h.nis[k])))


@pytest.fixture(scope="module")
def fleet() -> dict[str, SimulatedPlant]:
    plants = [
        *simulated_fleet("lorenz", 1, seed=1, duration_s=1.5),
        *simulated_fleet("van_der_pol", 1, seed=1),
        *simulated_fleet("maglev", 1, seed=1, duration_s=0.3),
        *simulated_fleet("drifting_msd", 1, seed=1),
    ]
    return {p.plant_id: p for p in plants}


@pytest.fixture(scope="module")
def recording(fleet: dict[str, SimulatedPlant]) -> Recording:
    rec = Recording()
    for plant in fleet.values():
        record(rec, plant)
    drifting = fleet["drifting-msd-000"]
    assert drifting.theta_after is not None
    rec.add_alert(DriftAlert(
        alert_id="a-1", plant_id=drifting.plant_id, epoch=0, seq=3200, t=3.2, change_seq=2500,
        change_t=2.5, detector="cusum", statistic=9.1, threshold=8.0,
        theta_before=drifting.theta, theta_now=drifting.theta_after,
        changes=[TermChange(term="x2':x1", index=6, before=-84.0, now=-40.0, delta_sigma=-12.0)],
        action="alert"))
    rec.add_alert(DriftAlert(
        alert_id="a-1", plant_id=drifting.plant_id, epoch=0, seq=4200, t=4.2, detector="cusum",
        statistic=1.0, threshold=8.0, theta_before=drifting.theta,
        theta_now=drifting.theta_after, action="alert", cleared=True))
    return rec


def assert_png(path: Path) -> None:
    data = path.read_bytes()
    assert data[:8] == PNG_MAGIC
    assert len(data) > 10_000
    pixels = imread(path)
    assert pixels.ndim == 3
    assert pixels.shape[0] > 200
    assert pixels.shape[1] > 200
    assert float(pixels.std()) > 0.0


def test_recording_accessors(recording: Recording, fleet: dict[str, SimulatedPlant]) -> None:
    assert recording.plant_ids == sorted(fleet)
    lorenz = recording.series("lorenz-000")
    assert lorenz.theta.shape == (75, 30)
    assert lorenz.theta_std.shape == (75, 30)
    assert lorenz.t[0] == pytest.approx(0.019)
    assert lorenz.seq[-1] == 1499
    assert np.all(np.diff(lorenz.t) > 0)
    # Real estimates: converging on the plant's truth.
    truth = fleet["lorenz-000"].theta
    assert np.abs(lorenz.theta[-1] - truth).max() < 0.05 * np.abs(truth).max()
    assert len(recording.alerts("drifting-msd-000")) == 2
    assert recording.alerts("lorenz-000") == []
    with pytest.raises(InvalidArgumentError):
        recording.series("nobody")
    with pytest.raises(InvalidArgumentError):
        recording.add_param("not an update")  # type: ignore[arg-type]


def test_recording_round_trips_through_json_lines(recording: Recording, tmp_path: Path) -> None:
    path = recording.save(tmp_path / "run.jsonl")
    lines = path.read_text().splitlines()
    assert lines[0] == '{"format": "wynda.recording", "version": 1}'
    assert len(lines) == 1 + len(recording)
    loaded = Recording.load(path)
    assert loaded.plant_ids == recording.plant_ids
    for plant_id in recording.plant_ids:
        for got, sent in ((loaded.updates(plant_id), recording.updates(plant_id)),
                          (loaded.alerts(plant_id), recording.alerts(plant_id))):
            # Messages hold numpy arrays (no ==): compare their wire bytes.
            assert [codec.encode(m) for m in got] == [codec.encode(m) for m in sent]
        a, b = loaded.series(plant_id), recording.series(plant_id)
        np.testing.assert_array_equal(a.theta, b.theta)  # JSON keeps float64 exactly


def test_recording_load_refuses_other_files(tmp_path: Path) -> None:
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"format": "something else"}\n')
    with pytest.raises(InvalidArgumentError):
        Recording.load(bad)
    bad.write_text('{"format": "wynda.recording", "version": 1}\n{"type": "Pickle"}\n')
    with pytest.raises(InvalidArgumentError):
        Recording.load(bad)
    bad.write_text('{"format": "wynda.recording", "version": 1}\n'
                   '{"type": "ParamUpdate", "message": {"plant_id": "a/b"}}\n')
    with pytest.raises(SchemaError):
        Recording.load(bad)


def test_plot_convergence(recording: Recording, fleet: dict[str, SimulatedPlant],
                          tmp_path: Path) -> None:
    plants = {pid: p.theta for pid, p in fleet.items() if pid != "drifting-msd-000"}
    names = {pid: fleet[pid].term_names for pid in plants}
    out = plot_convergence(recording, plants, tmp_path / "convergence.png", names,
                           title="per-system convergence")
    assert out == tmp_path / "convergence.png"
    assert_png(out)
    with pytest.raises(InvalidArgumentError):
        plot_convergence(recording, {}, tmp_path / "x.png")
    with pytest.raises(InvalidArgumentError):
        plot_convergence(recording, {"lorenz-000": np.ones(3)}, tmp_path / "x.png")


def test_plot_drift(recording: Recording, fleet: dict[str, SimulatedPlant],
                    tmp_path: Path) -> None:
    plant = fleet["drifting-msd-000"]
    assert plant.theta_after is not None
    assert plant.t_change is not None
    # Alert times from the recording (the cleared follow-up is not an alert).
    out = plot_drift(recording, plant.plant_id, plant.theta, plant.theta_after, plant.t_change,
                     None, tmp_path / "drift.png", "x2':x1", plant.term_names)
    assert_png(out)
    # Scalars and explicit times work too; an unknown term name does not.
    j = plant.term_names.index("x2':x1")
    assert_png(plot_drift(recording, plant.plant_id, float(plant.theta[j]),
                          float(plant.theta_after[j]), 2.5, [3.1], tmp_path / "d2.png", j))
    with pytest.raises(InvalidArgumentError):
        plot_drift(recording, plant.plant_id, 1.0, 2.0, 2.5, [], tmp_path / "x.png", "k",
                   plant.term_names)


def test_plot_throughput(tmp_path: Path) -> None:
    t = np.arange(0.0, 30.0, 0.5)
    rate = 50_000 + 5_000 * np.sin(t)
    assert_png(plot_throughput(t, rate, tmp_path / "throughput.png"))
    with pytest.raises(InvalidArgumentError):
        plot_throughput(t, rate[:-1], tmp_path / "x.png")


def test_plot_plant(recording: Recording, fleet: dict[str, SimulatedPlant],
                    tmp_path: Path) -> None:
    plant = fleet["maglev-000"]
    assert_png(plot_plant(recording, plant.plant_id, tmp_path / "maglev.png", plant.term_names,
                          truth=plant.theta))
    # Without names: one panel; the drifting plant's alert is marked.
    assert_png(plot_plant(recording, "drifting-msd-000", tmp_path / "msd.png"))
    with pytest.raises(InvalidArgumentError):
        plot_plant(recording, plant.plant_id, tmp_path / "x.png", ["too", "few"])
