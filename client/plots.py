"""Figures from recorded service output: convergence, a drift episode, throughput, one plant.

Pure functions from data to PNG files. Matplotlib is used through its object API
(:class:`matplotlib.figure.Figure` on an Agg canvas), never ``pyplot``: no global figure
state, no GUI backend, safe in a service or a test run in parallel.

:class:`Recording` collects what the service publishes (ParamUpdates, DriftAlerts) per plant and
keeps it as JSON lines written with :mod:`schemas.codec` (never pickle), so a demo can record
now and plot later (``wynda plot <id>``).
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
import numpy.typing as npt
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from schemas import codec
from schemas.errors import InvalidArgumentError
from schemas.messages import DriftAlert, ParamUpdate

__all__ = [
    "ParamSeries",
    "Recording",
    "plot_convergence",
    "plot_drift",
    "plot_plant",
    "plot_throughput",
]

FloatArray = npt.NDArray[np.float64]

_FORMAT = "wynda.recording"
_VERSION = 1
_DPI = 110
_TYPES: dict[str, type[ParamUpdate] | type[DriftAlert]] = {
    "ParamUpdate": ParamUpdate, "DriftAlert": DriftAlert}


class ParamSeries(NamedTuple):
    """One plant's recorded estimates, in arrival order: ``t`` (N,), ``seq`` (N,) int64,
    ``epoch`` (N,) int64, ``theta`` (N, p), ``theta_std`` (N, p)."""

    t: FloatArray
    seq: npt.NDArray[np.int64]
    epoch: npt.NDArray[np.int64]
    theta: FloatArray
    theta_std: FloatArray


class Recording:
    """ParamUpdates and DriftAlerts per plant, in the order they were added.

    Thread-safe: `add_param` and `add_alert` can be given straight to subscriptions (each
    runs its callbacks on a thread of its own) while another thread reads or saves.
    """

    def __init__(self) -> None:
        self._params: dict[str, list[ParamUpdate]] = {}
        self._alerts: dict[str, list[DriftAlert]] = {}
        self._lock = threading.Lock()

    def add_param(self, update: ParamUpdate) -> None:
        """Record one ParamUpdate (under its plant_id)."""
        if not isinstance(update, ParamUpdate):
            raise InvalidArgumentError("update", "a ParamUpdate", type(update).__name__)
        with self._lock:
            self._params.setdefault(update.plant_id, []).append(update)

    def add_alert(self, alert: DriftAlert) -> None:
        """Record one DriftAlert (raised or cleared)."""
        if not isinstance(alert, DriftAlert):
            raise InvalidArgumentError("alert", "a DriftAlert", type(alert).__name__)
        with self._lock:
            self._alerts.setdefault(alert.plant_id, []).append(alert)

    @property
    def plant_ids(self) -> list[str]:
        """Every plant with at least one message, sorted."""
        with self._lock:
            return sorted(set(self._params) | set(self._alerts))

    def __len__(self) -> int:
        with self._lock:
            return sum(map(len, self._params.values())) + sum(map(len, self._alerts.values()))

    def updates(self, plant_id: str) -> list[ParamUpdate]:
        """The plant's ParamUpdates (empty if none)."""
        with self._lock:
            return list(self._params.get(plant_id, ()))

    def alerts(self, plant_id: str) -> list[DriftAlert]:
        """The plant's DriftAlerts (empty if none)."""
        with self._lock:
            return list(self._alerts.get(plant_id, ()))

    def series(self, plant_id: str) -> ParamSeries:
        """The plant's estimates as arrays; InvalidArgumentError if it has no ParamUpdate.

        Updates of different parameter counts (a re-registration with another library) cannot
        be stacked: only those of the latest epoch are returned then.
        """
        updates = self.updates(plant_id)
        if not updates:
            raise InvalidArgumentError(
                "plant_id", "a plant with recorded ParamUpdates", repr(plant_id))
        p = updates[-1].theta.shape[0]
        if any(u.theta.shape[0] != p for u in updates):
            latest = updates[-1].epoch
            updates = [u for u in updates if u.epoch == latest]
        return ParamSeries(
            t=np.array([u.t for u in updates], dtype=np.float64),
            seq=np.array([u.seq for u in updates], dtype=np.int64),
            epoch=np.array([u.epoch for u in updates], dtype=np.int64),
            theta=np.stack([u.theta for u in updates]).astype(np.float64),
            theta_std=np.stack([u.theta_std for u in updates]).astype(np.float64),
        )

    # ---- files ------------------------------------------------------------------------------

    def save(self, path: str | Path) -> Path:
        """Write as JSON lines: a header line, then one ``{"type": …, "message": …}`` per
        message (the message in the wire JSON of :func:`schemas.codec.encode`)."""
        out = Path(path)
        with out.open("wb") as f:
            f.write(json.dumps({"format": _FORMAT, "version": _VERSION}).encode() + b"\n")
            for plant_id in self.plant_ids:
                for msg in [*self.updates(plant_id), *self.alerts(plant_id)]:
                    name = type(msg).__name__
                    f.write(b'{"type":"' + name.encode() + b'","message":'
                            + codec.encode(msg, "json") + b"}\n")
        return out

    @classmethod
    def load(cls, path: str | Path) -> Recording:
        """Read a file written by :meth:`save`; every message is validated by the codec.

        Raises:
            InvalidArgumentError: not a recording (header), an unknown message type, or a
                message the codec refuses (its SchemaError, with the line number).
        """
        recording = cls()
        with Path(path).open("rb") as f:
            header = f.readline()
            try:
                head = json.loads(header)
            except ValueError:
                head = None
            if not isinstance(head, dict) or head.get("format") != _FORMAT or head.get(
                    "version") != _VERSION:
                raise InvalidArgumentError(
                    "path", f"a {_FORMAT} file, version {_VERSION}", repr(header[:60]))
            for number, line in enumerate(f, start=2):
                if not line.strip():
                    continue
                try:
                    entry = json.loads(line)
                except ValueError:
                    raise InvalidArgumentError(f"line {number}", "a JSON object",
                                               repr(line[:60])) from None
                name = entry.get("type") if isinstance(entry, dict) else None
                kind = _TYPES.get(name) if isinstance(name, str) else None
                if kind is None or not isinstance(entry.get("message"), dict):
                    raise InvalidArgumentError(
                        f"line {number}", "a ParamUpdate or DriftAlert entry", repr(line[:60]))
                payload = json.dumps(entry["message"]).encode()
                msg = codec.decode(payload, codec.JSON_ENCODING, kind)
                if isinstance(msg, ParamUpdate):
                    recording.add_param(msg)
                else:
                    recording.add_alert(msg)
        return recording


# --- helpers --------------------------------------------------------------------------------------


def _figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=_DPI, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _write(fig: Figure, path: str | Path) -> Path:
    out = Path(path)
    fig.savefig(out, format="png", dpi=_DPI)
    return out


def _names(term_names: Sequence[str] | None, p: int) -> list[str]:
    if term_names is None:
        return [f"θ{j}" for j in range(p)]
    names = list(term_names)
    if len(names) != p:
        raise InvalidArgumentError("term_names", f"{p} names", f"{len(names)}")
    return names


def _vector(name: str, value: npt.ArrayLike, p: int) -> FloatArray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.shape != (p,) or not np.isfinite(arr).all():
        raise InvalidArgumentError(name, f"{p} finite numbers, shape ({p},)",
                                   f"shape {arr.shape}")
    return arr


def _term_index(term: int | str, names: Sequence[str] | None, p: int) -> int:
    if isinstance(term, str):
        if names is None or term not in names:
            raise InvalidArgumentError("term", "a name of term_names", repr(term))
        return list(names).index(term)
    if isinstance(term, bool) or not isinstance(term, int | np.integer) or not 0 <= term < p:
        raise InvalidArgumentError("term", f"an index from 0 to {p - 1} or a term name",
                                   repr(term))
    return int(term)


def _band(ax: Axes, t: FloatArray, mean: FloatArray, std: FloatArray, color: str,
          label: str, span: float | None = None) -> None:
    """θ̂(t) with its ±2σ band; with ``span`` the band is drawn only where it is narrower than
    that (the first samples' σ is ~√Pθ0, hundreds of units: a band there would only paint the
    whole panel)."""
    where = None if span is None else (4 * std <= span)
    ax.fill_between(t, mean - 2 * std, mean + 2 * std, where=where, color=color, alpha=0.15,
                    linewidth=0)
    ax.plot(t, mean, color=color, linewidth=1.3, label=label)


def _span(values: FloatArray) -> float:
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return 1.0
    low, high = np.percentile(finite, [2, 98])
    return float(max(high - low, 1e-9))


def _colors(count: int) -> list[str]:
    return [f"C{i % 10}" for i in range(count)]


def _grid(count: int) -> tuple[int, int]:
    cols = min(count, 3) if count > 1 else 1
    return math.ceil(count / cols), cols


def _limits(ax: Axes, values: FloatArray) -> None:
    """Keep the axis on the estimates' settled range: a few early transients of θ̂ (or a ±2σ
    band of 10⁴ at the start) would otherwise flatten everything that matters."""
    finite = values[np.isfinite(values)]
    if finite.size == 0:
        return
    low, high = np.percentile(finite, [2, 98])
    pad = 0.15 * max(high - low, 1e-9 + 0.05 * max(abs(low), abs(high)))
    ax.set_ylim(low - pad, high + pad)


# --- figures --------------------------------------------------------------------------------------


def plot_convergence(
    recording: Recording,
    plants: Mapping[str, npt.ArrayLike],
    path: str | Path,
    term_names: Mapping[str, Sequence[str]] | Sequence[str] | None = None,
    *,
    title: str | None = None,
) -> Path:
    """A grid of panels, one per plant: θ̂(t) of each nonzero true term with a ±2σ band, the
    true value dashed in the same colour.

    Args:
        recording: the ParamUpdates.
        plants: plant id → true θ (p,) in the library's order (e.g. ``SimulatedPlant.theta``;
            physical parameters map to it with ``system.theta_from_physical``). One panel per
            entry, in the mapping's order: pass one plant per system for a per-system figure.
        path: the PNG to write.
        term_names: the θ names (``"x2':x1"``), one sequence for every plant or a mapping plant
            id → names; default ``θ0 … θp−1``.
        title: a figure title.
    """
    if not plants:
        raise InvalidArgumentError("plants", "at least one plant id and its true θ", "none")
    rows, cols = _grid(len(plants))
    fig = _figure(5.2 * cols, 3.4 * rows)
    axes = fig.subplots(rows, cols, squeeze=False)
    for ax, (plant_id, truth_value) in zip(axes.flat, plants.items(), strict=False):
        series = recording.series(plant_id)
        p = series.theta.shape[1]
        truth = _vector(f"plants[{plant_id!r}]", truth_value, p)
        names = _names(term_names.get(plant_id) if isinstance(term_names, Mapping)
                       else term_names, p)
        shown = np.flatnonzero(truth != 0.0)
        span = _span(np.concatenate([series.theta[:, shown].ravel(), truth[shown]]))
        for j, color in zip(shown, _colors(shown.size), strict=True):
            _band(ax, series.t, series.theta[:, j], series.theta_std[:, j], color, names[j],
                  span)
            ax.axhline(truth[j], color=color, linestyle="--", linewidth=0.9)
        _limits(ax, np.concatenate([series.theta[:, shown].ravel(), truth[shown]]))
        ax.set_title(plant_id, fontsize=10)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("θ̂ (±2σ), true dashed")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=2, loc="best")
    for ax in list(axes.flat)[len(plants):]:
        ax.set_axis_off()
    if title:
        fig.suptitle(title)
    return _write(fig, path)


def plot_drift(
    recording: Recording,
    plant_id: str,
    truth_before: float | npt.ArrayLike,
    truth_after: float | npt.ArrayLike,
    t_change: float,
    alert_times: Sequence[float] | None,
    path: str | Path,
    term: int | str = 0,
    term_names: Sequence[str] | None = None,
) -> Path:
    """One parameter through a drift episode: θ̂ with ±2σ, the truth before and after (a
    dashed step at ``t_change``), the change time and each alert (vertical lines, labelled).

    Args:
        truth_before, truth_after: the true value of the term, or the whole true θ (p,).
        alert_times: when alerts were raised; None: the recording's non-cleared DriftAlerts
            for the plant.
        term: the θ index, or a name of ``term_names``.
    """
    series = recording.series(plant_id)
    p = series.theta.shape[1]
    j = _term_index(term, term_names, p)
    label = _names(term_names, p)[j]

    def value(name: str, v: float | npt.ArrayLike) -> float:
        arr = np.asarray(v, dtype=np.float64)
        out = float(arr) if arr.ndim == 0 else float(_vector(name, arr, p)[j])
        if not math.isfinite(out):
            raise InvalidArgumentError(name, "a finite number", repr(v))
        return out

    before, after = value("truth_before", truth_before), value("truth_after", truth_after)
    if not math.isfinite(float(t_change)):
        raise InvalidArgumentError("t_change", "a finite number", repr(t_change))
    times = ([a.t for a in recording.alerts(plant_id) if not a.cleared]
             if alert_times is None else [float(a) for a in alert_times])

    fig = _figure(8.0, 4.2)
    ax = fig.subplots()
    _band(ax, series.t, series.theta[:, j], series.theta_std[:, j], "C0", f"θ̂ {label}")
    t0, t1 = float(series.t.min()), float(series.t.max())
    ax.plot([min(t0, t_change), t_change, t_change, max(t1, t_change)],
            [before, before, after, after], color="k", linestyle="--", linewidth=1.0,
            label="truth")
    ax.axvline(t_change, color="0.4", linestyle=":", linewidth=1.2)
    ax.annotate(f"change {t_change:g} s", (t_change, 0.02), xycoords=("data", "axes fraction"),
                rotation=90, fontsize=8, color="0.3", ha="right", va="bottom")
    for k, when in enumerate(times):
        ax.axvline(when, color="C3", linewidth=1.5, label="alert" if k == 0 else None)
        ax.annotate(f"alert {when - t_change:+.2f} s", (when, 0.98),
                    xycoords=("data", "axes fraction"), rotation=90, fontsize=8, color="C3",
                    ha="left", va="top")
    _limits(ax, np.concatenate([series.theta[:, j], [before, after]]))
    ax.set_title(f"{plant_id}: drift of {label}")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("θ̂ (±2σ)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    return _write(fig, path)


def plot_throughput(times: npt.ArrayLike, samples_per_s: npt.ArrayLike,
                    path: str | Path, *, title: str = "fleet throughput") -> Path:
    """Samples per second over time (e.g. from ServiceStats deltas), with the mean dashed."""
    t = np.asarray(times, dtype=np.float64)
    rate = np.asarray(samples_per_s, dtype=np.float64)
    if t.ndim != 1 or t.shape != rate.shape or t.size == 0:
        raise InvalidArgumentError("times, samples_per_s", "two 1-D arrays of one length >= 1",
                                   f"shapes {t.shape} and {rate.shape}")
    if not (np.isfinite(t).all() and np.isfinite(rate).all()):
        raise InvalidArgumentError("times, samples_per_s", "finite numbers", "a non-finite value")
    fig = _figure(8.0, 3.6)
    ax = fig.subplots()
    ax.plot(t, rate, color="C0", linewidth=1.4, marker="o" if t.size < 40 else None,
            markersize=3, label="samples/s")
    mean = float(rate.mean())
    ax.axhline(mean, color="C1", linestyle="--", linewidth=1.0, label=f"mean {mean:,.0f}/s")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("samples / s")
    ax.set_ylim(bottom=0)
    ax.set_title(title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _write(fig, path)


def plot_plant(recording: Recording, plant_id: str, path: str | Path,
               term_names: Sequence[str] | None = None,
               truth: npt.ArrayLike | None = None) -> Path:
    """Every parameter of one plant over time, ±2σ, one panel per equation when the names
    are qualified (``"x2':x1"``: grouped by the part before ``:``), else one panel.

    Alerts of the plant are marked as vertical lines; ``truth`` (p,), if given, is dashed.
    """
    series = recording.series(plant_id)
    p = series.theta.shape[1]
    names = _names(term_names, p)
    true = None if truth is None else _vector("truth", truth, p)
    groups: dict[str, list[int]] = {}
    for j, name in enumerate(names):
        key = name.split(":", 1)[0] if term_names is not None and ":" in name else ""
        groups.setdefault(key, []).append(j)
    fig = _figure(8.0, 2.8 * len(groups) + 0.6)
    axes = fig.subplots(len(groups), 1, squeeze=False, sharex=True)[:, 0]
    alerts = [a for a in recording.alerts(plant_id) if not a.cleared]
    for ax, (equation, members) in zip(axes, groups.items(), strict=True):
        for j, color in zip(members, _colors(len(members)), strict=True):
            short = names[j].split(":", 1)[1] if equation else names[j]
            _band(ax, series.t, series.theta[:, j], series.theta_std[:, j], color, short,
                  _span(series.theta[:, members].ravel()))
            if true is not None:
                ax.axhline(true[j], color=color, linestyle="--", linewidth=0.9)
        for k, alert in enumerate(alerts):
            ax.axvline(alert.t, color="C3", linewidth=1.2, label="alert" if k == 0 else None)
        _limits(ax, series.theta[:, members].ravel())
        ax.set_ylabel(f"{equation} θ̂" if equation else "θ̂ (±2σ)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="best")
    axes[0].set_title(f"{plant_id}: parameters (±2σ)")
    axes[-1].set_xlabel("t [s]")
    return _write(fig, path)
