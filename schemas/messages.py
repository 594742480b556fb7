"""The messages of the wire contract, as pydantic v2 models.

Every message carries ``v`` (the schema version, 1). Models are frozen and refuse unknown
fields; arrays are float64 numpy arrays inside Python, nested number lists in JSON, and packed
little-endian float64 in msgpack (see `schemas.codec`). Every number must be finite.

Shapes of Sample / SampleBatch can only be checked against the plant they are for: use
`PlantSpec.check_sample` / `check_batch` (the service does; the codec's fast path enforces the
same rules without building models).

Units: time in seconds on the plant's clock, θ in the physical continuous-time units of the
plant's equations (Ψ carries dt), σθ in θ's units.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal, Self

import numpy as np
from pydantic import (
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    PlainSerializer,
    PlainValidator,
    WithJsonSchema,
    model_validator,
)

from schemas import limits
from schemas.checks import check_covariance
from schemas.errors import InvalidArgumentError, SchemaError
from schemas.keys import PLANT_ID_PATTERN
from schemas.library import CandidateLibrary

__all__ = [
    "MESSAGE_TYPES",
    "ControlReply",
    "DriftAlert",
    "DriftSettings",
    "ErrorCode",
    "ErrorReport",
    "HealthSummary",
    "Message",
    "ModelSnapshot",
    "ParamUpdate",
    "PlantSpec",
    "PublishSettings",
    "Sample",
    "SampleBatch",
    "ServiceStats",
    "TermChange",
]

SCHEMA_VERSION = 1


# --- arrays -------------------------------------------------------------------------------------


def _array_validator(ndim: int) -> PlainValidator:
    def validate(value: Any) -> np.ndarray:
        if isinstance(value, np.ndarray):
            array = value
        elif isinstance(value, list | tuple):
            try:
                array = np.array(value, dtype=np.float64)
            except (ValueError, TypeError, OverflowError):
                raise ValueError(f"expected a {ndim}-D array of numbers") from None
            leaves = _flat_leaves(value, ndim)
            if any(isinstance(x, bool) for x in leaves):
                raise ValueError("expected numbers, got a boolean")
            for leaf in leaves:  # np.array would turn "2" into 2.0
                if not isinstance(leaf, int | float | np.integer | np.floating | list | tuple):
                    raise ValueError(f"expected numbers, got {type(leaf).__name__}")
        else:
            raise ValueError(f"expected a {ndim}-D array of numbers, got {type(value).__name__}")
        if array.dtype.kind not in "fiu":
            raise ValueError(f"expected real numbers, got dtype {array.dtype}")
        if array.ndim != ndim:
            raise ValueError(f"expected a {ndim}-D array, got shape {array.shape}")
        array = np.array(array, dtype=np.float64)  # our own copy: messages are immutable
        if not np.isfinite(array).all():
            index = tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])
            raise ValueError(f"expected finite numbers, got {array[index]!r} at index {index}")
        array.flags.writeable = False
        return array

    return PlainValidator(validate)


def _flat_leaves(value: Any, depth: int) -> list[Any]:
    if depth == 0:
        return [value]
    out: list[Any] = []
    for item in value:
        out.extend(_flat_leaves(item, depth - 1) if isinstance(item, list | tuple) else [item])
    return out


def _schema(ndim: int) -> dict[str, Any]:
    schema: dict[str, Any] = {"type": "number"}
    for _ in range(ndim):
        schema = {"type": "array", "items": schema}
    return schema


_to_list = PlainSerializer(lambda a: a.tolist(), when_used="json")
Vector = Annotated[np.ndarray, _array_validator(1), _to_list, WithJsonSchema(_schema(1))]
Matrix = Annotated[np.ndarray, _array_validator(2), _to_list, WithJsonSchema(_schema(2))]
Array3 = Annotated[np.ndarray, _array_validator(3), _to_list, WithJsonSchema(_schema(3))]

PlantId = Annotated[
    # Anchored: pydantic (and JSON Schema) search for the pattern anywhere in the string.
    str, Field(pattern=f"^{PLANT_ID_PATTERN.pattern}$", max_length=limits.MAX_PLANT_ID_LENGTH)
]
Text = Annotated[str, Field(max_length=limits.MAX_STRING)]


def _integer(value: Any) -> Any:
    """Wire integers are integers: refuse bool, float and str before pydantic's lax mode
    would coerce them (True → 1, 3.0 → 3, "3" → 3). The codec's fast path applies the same rule."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"expected an integer, got {type(value).__name__}")
    return int(value)


def _real(value: Any) -> Any:
    """Wire numbers are numbers: refuse bool and str (lax mode coerces True and "1.5")."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"expected a number, got {type(value).__name__}")
    return value


Seq = Annotated[int, Field(ge=0, le=2**63 - 1), BeforeValidator(_integer)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False), BeforeValidator(_real)]
Forgetting = Annotated[float, Field(gt=0.0, le=1.0, allow_inf_nan=False), BeforeValidator(_real)]
PositiveFloat = Annotated[float, Field(gt=0.0, allow_inf_nan=False), BeforeValidator(_real)]
Covariance = PositiveFloat | Matrix
Flag = Annotated[bool, Field(strict=True)]  # true/false only: lax mode would take "yes" and 1

_int = BeforeValidator(_integer)
_num = BeforeValidator(_real)
NStates = Annotated[int, Field(ge=1, le=limits.MAX_STATES), _int]
NParams = Annotated[int, Field(ge=1, le=limits.MAX_PARAMS), _int]
NInputs = Annotated[int, Field(ge=0, le=limits.MAX_INPUTS), _int]
ParamIndex = Annotated[int, Field(ge=0, lt=limits.MAX_PARAMS), _int]
SampleCount = Annotated[int, Field(ge=0, le=10_000_000), _int]
PublishEvery = Annotated[int, Field(ge=1, le=1_000_000), _int]
RateHz = Annotated[float, Field(gt=0.0, le=10_000.0, allow_inf_nan=False), _num]
Threshold = Annotated[float, Field(gt=0.0, le=1e6, allow_inf_nan=False), _num]
NonNegative = Annotated[float, Field(ge=0.0, allow_inf_nan=False), _num]


class Message(BaseModel):
    """Base of every message: frozen, no unknown fields, a schema version."""

    model_config = ConfigDict(
        frozen=True, extra="forbid", arbitrary_types_allowed=True, strict=False
    )
    v: Annotated[Literal[1], BeforeValidator(_integer)] = Field(
        default=1, description="schema version"
    )


# --- the plant's configuration -------------------------------------------------------------------


class PublishSettings(BaseModel):
    """When the service publishes a ParamUpdate: every `every`-th applied sample, but at most
    `max_rate_hz` times a second (None: no rate limit)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    every: PublishEvery = 10
    max_rate_hz: RateHz | None = 20.0


class DriftSettings(BaseModel):
    """Drift detection (`service.engine.DriftBank`): a detector on the calibrated, windowed
    score of the innovations, its threshold (σ units; σ·samples for the CUSUM and
    Page–Hinkley sums), warm-up and cool-down in samples, and the action taken on an alarm
    (``inflate``: re-open the changed parameters so the observer re-identifies them)."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    enabled: Flag = True
    detector: Literal["cusum", "page_hinkley", "glr"] = "cusum"
    threshold: Threshold | None = Field(
        default=None, description="None: the detector's calibrated default (cusum and "
        "page_hinkley 8 σ·samples, glr 7 σ)")
    warmup: SampleCount = 1000
    cooldown: SampleCount = 1000
    action: Literal["alert", "inflate", "lower_lambda"] = "inflate"


class PlantSpec(Message):
    """How to identify one plant. Minimal: ``{"library": …, "dt": 0.001}`` or
    ``{"n_states": 2, "n_params": 6, "dt": 0.001}``.

    With a `library` the service builds Ψ from y and u; without one every sample carries Ψ.
    Covariances are a positive scalar s (meaning s·I) or a full symmetric positive definite
    matrix. Defaults are the author's settings (Hasan 2024): λx 0.995, λθ 0.999, Px0 = 0.1 I,
    Pθ0 = 0.1/dt² I (0.1 I in dt-free units, since Ψ carries dt), Rx = Rθ = I, θ0 = 0, and
    x0 = the first measurement.
    """

    n_states: NStates | None = None
    n_params: NParams | None = None
    n_inputs: NInputs | None = None
    library: CandidateLibrary | None = None
    dt: PositiveFloat
    lambda_x: Forgetting = 0.995
    lambda_theta: Forgetting = 0.999
    P_x0: Covariance = 0.1
    P_theta0: Covariance | None = Field(default=None, description="default 0.1/dt² (dt-free 0.1)")
    R_x: Covariance = 1.0
    R_theta: Covariance = 1.0
    x0: Vector | None = Field(default=None, description="default: the first measurement")
    theta0: Vector | None = Field(default=None, description="default: zeros")
    variant: Literal["paper", "matlab"] = "paper"
    safeguards: Flag = True
    P_theta_trace_cap: PositiveFloat | None = Field(
        default=None, description="bound on trace(Pθ); default trace(Pθ0)"
    )
    publish: PublishSettings = PublishSettings()
    drift: DriftSettings = DriftSettings()

    @model_validator(mode="before")
    @classmethod
    def _library_size(cls, data: Any) -> Any:
        """Refuse an oversized library before its terms are parsed and compiled: counting is
        cheap, parsing 10⁵ terms of a hostile spec would take seconds."""
        library = data.get("library") if isinstance(data, dict) else None
        equations = library.get("equations") if isinstance(library, dict) else None
        if isinstance(equations, list | tuple):
            sizes = [len(eq) if isinstance(eq, list | tuple) else 0 for eq in equations]
            if len(sizes) > limits.MAX_STATES or sum(sizes) > limits.MAX_PARAMS or max(
                sizes, default=0
            ) > limits.MAX_TERMS_PER_EQUATION:
                raise ValueError(
                    f"library: expected at most {limits.MAX_STATES} equations of at most "
                    f"{limits.MAX_TERMS_PER_EQUATION} terms and {limits.MAX_PARAMS} terms in "
                    f"all, got {len(sizes)} equations of {max(sizes)} terms at most, "
                    f"{sum(sizes)} in all"
                )
        return data

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        lib = self.library
        if lib is not None:
            if lib.n_states > limits.MAX_STATES or lib.n_params > limits.MAX_PARAMS or (
                lib.n_inputs > limits.MAX_INPUTS
            ):
                raise ValueError(
                    f"library: expected at most {limits.MAX_STATES} states, "
                    f"{limits.MAX_PARAMS} parameters and {limits.MAX_INPUTS} inputs, got "
                    f"{lib.n_states}, {lib.n_params}, {lib.n_inputs}"
                )
            for name, value, implied in (
                ("n_states", self.n_states, lib.n_states),
                ("n_params", self.n_params, lib.n_params),
                ("n_inputs", self.n_inputs, lib.n_inputs),
            ):
                if value is not None and value != implied:
                    raise ValueError(f"{name}: the library implies {implied}, got {value}")
        elif self.n_states is None or self.n_params is None:
            raise ValueError("n_states and n_params are required when no library is given")
        n, p = self.n, self.p
        for name, size in (("P_x0", n), ("P_theta0", p), ("R_x", n), ("R_theta", n)):
            value = getattr(self, name)
            if isinstance(value, np.ndarray):
                try:
                    check_covariance(value, name, size, definite=True)
                except InvalidArgumentError as exc:
                    raise ValueError(str(exc)) from None
        for name, size in (("x0", n), ("theta0", p)):
            value = getattr(self, name)
            if value is not None and value.shape != (size,):
                raise ValueError(f"{name}: expected shape ({size},), got {value.shape}")
        return self

    @property
    def n(self) -> int:
        return self.library.n_states if self.library is not None else int(self.n_states or 0)

    @property
    def p(self) -> int:
        return self.library.n_params if self.library is not None else int(self.n_params or 0)

    @property
    def m(self) -> int:
        if self.library is not None:
            return self.library.n_inputs
        return int(self.n_inputs or 0)

    def matrix(self, name: Literal["P_x0", "P_theta0", "R_x", "R_theta"]) -> np.ndarray:
        """A covariance as a full matrix (a scalar s becomes s·I; P_theta0's default 0.1/dt²)."""
        value = getattr(self, name)
        size = self.p if name == "P_theta0" else self.n
        if value is None:
            value = 0.1 / self.dt**2
        if isinstance(value, np.ndarray):
            return np.array(value, dtype=np.float64)
        return float(value) * np.eye(size)

    def check_sample(self, sample: Sample) -> None:
        """Raise SchemaError unless `sample` fits this plant (shapes; Ψ or a library)."""
        _check_columns(self, sample.y[None, :], None if sample.u is None else sample.u[None, :],
                       None if sample.psi is None else sample.psi[None, :, :], batch=False)

    def check_batch(self, batch: SampleBatch) -> None:
        """Raise SchemaError unless every row of `batch` fits this plant."""
        _check_columns(self, batch.y, batch.u, batch.psi, batch=True)


def _check_columns(spec: PlantSpec, Y: np.ndarray, U: np.ndarray | None,
                   Psi: np.ndarray | None, *, batch: bool) -> None:
    """Shapes of (K, ·) columns against the spec; `batch` only changes how errors read."""
    n, m, p = spec.n, spec.m, spec.p

    def shape(*dims: int) -> str:
        return "(K, " + ", ".join(map(str, dims)) + ")" if batch else str(tuple(dims))

    def got(array: np.ndarray) -> str:
        return f"shape {array.shape if batch else array.shape[1:]}"

    if Y.shape[1:] != (n,):
        raise SchemaError("y", f"shape {shape(n)}", got(Y))
    if m > 0 and U is None and spec.library is not None:
        raise SchemaError("u", f"shape {shape(m)} (the plant has {m} inputs)", "no u")
    if U is not None and U.shape[1:] != (m,):
        raise SchemaError("u", f"shape {shape(m)}", got(U))
    if Psi is None and spec.library is None:
        raise SchemaError("psi", f"shape {shape(n, p)} (the plant has no library)", "no psi")
    if Psi is not None and Psi.shape[1:] != (n, p):
        raise SchemaError("psi", f"shape {shape(n, p)}", got(Psi))


# --- data ---------------------------------------------------------------------------------------


class Sample(Message):
    """One measurement of one plant (the plant id is the key's). `seq` strictly increases per
    plant; `psi` is required unless the plant's spec has a library."""

    seq: Seq
    t: FiniteFloat
    y: Vector
    u: Vector | None = None
    psi: Matrix | None = None

    @model_validator(mode="after")
    def _bounded(self) -> Self:
        _check_dims(self.y.shape[0], None if self.u is None else self.u.shape[0], self.psi)
        return self


class SampleBatch(Message):
    """K samples of one plant, column by column: row k of every column is sample k. `seq`
    strictly increases within the batch."""

    seq: Annotated[list[Seq], Field(min_length=1, max_length=limits.MAX_BATCH)]
    t: Vector
    y: Matrix
    u: Matrix | None = None
    psi: Array3 | None = None

    @model_validator(mode="after")
    def _columns(self) -> Self:
        K = len(self.seq)
        for name in ("t", "y", "u", "psi"):
            column = getattr(self, name)
            if column is not None and column.shape[0] != K:
                raise ValueError(f"{name}: expected {K} rows (one per seq), got {column.shape[0]}")
        if any(b <= a for a, b in zip(self.seq, self.seq[1:], strict=False)):
            raise ValueError("seq: expected strictly increasing sequence numbers")
        _check_dims(self.y.shape[1], None if self.u is None else self.u.shape[1],
                    None if self.psi is None else self.psi[0])
        if self.psi is not None and self.psi.shape[1] != self.y.shape[1]:
            raise ValueError(f"psi: expected {self.y.shape[1]} rows per sample, got "
                             f"{self.psi.shape[1]}")
        return self


def _check_dims(n: int, m: int | None, psi: np.ndarray | None) -> None:
    if not 1 <= n <= limits.MAX_STATES:
        raise ValueError(f"y: expected 1 to {limits.MAX_STATES} states, got {n}")
    if m is not None and m > limits.MAX_INPUTS:
        raise ValueError(f"u: expected at most {limits.MAX_INPUTS} inputs, got {m}")
    if psi is not None:
        if psi.shape[0] != n:
            raise ValueError(f"psi: expected {n} rows (one per state), got {psi.shape[0]}")
        if not 1 <= psi.shape[1] <= limits.MAX_PARAMS:
            raise ValueError(f"psi: expected 1 to {limits.MAX_PARAMS} columns, got "
                             f"{psi.shape[1]}")


# --- what the service says --------------------------------------------------------------------


class ParamUpdate(Message):
    """The service's current estimate of one plant, published on …/params."""

    plant_id: PlantId
    epoch: Seq = Field(description="increments when the plant is reset or re-registered")
    seq: Seq = Field(description="the last applied sample")
    t: FiniteFloat
    theta: Vector
    theta_std: Vector
    x_hat: Vector
    innovation: Vector
    nis: NonNegative


class TermChange(BaseModel):
    """One parameter that moved, for a DriftAlert."""

    model_config = ConfigDict(frozen=True, extra="forbid")
    term: Text = Field(description="qualified name, e.g. \"x2':x1\" (equation : term)")
    index: ParamIndex
    before: FiniteFloat
    now: FiniteFloat
    delta_sigma: FiniteFloat = Field(description="(now − before) / σθ")


class DriftAlert(Message):
    """A detected parameter change of one plant (…/alert); `cleared` is the follow-up sent when
    the estimate has settled."""

    alert_id: Text
    plant_id: PlantId
    epoch: Seq
    seq: Seq = Field(description="sample at which the alarm was raised")
    t: FiniteFloat
    change_seq: Seq | None = Field(default=None, description="estimated change sample")
    change_t: FiniteFloat | None = None
    detector: Text
    statistic: FiniteFloat
    threshold: FiniteFloat
    theta_before: Vector
    theta_now: Vector
    changes: Annotated[list[TermChange], Field(max_length=limits.MAX_PARAMS)] = []
    action: Text
    cleared: Flag = False


class HealthSummary(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")
    ok: Flag
    problems: Annotated[list[Text], Field(max_length=64)] = []


class ModelSnapshot(Message):
    """Everything the service knows about one plant (reply to …/register and …/model)."""

    plant_id: PlantId
    epoch: Seq
    spec: PlantSpec
    theta: Vector
    theta_std: Vector
    x_hat: Vector
    term_names: Annotated[list[Text], Field(max_length=limits.MAX_PARAMS)]
    equations: Annotated[list[Text], Field(max_length=limits.MAX_STATES)] = []
    last_seq: Seq | None = None
    samples_applied: Seq = 0
    duplicates: Seq = 0
    gaps: Seq = 0
    unrecovered: Seq = 0
    rejected: Seq = 0
    health: HealthSummary = HealthSummary(ok=True)
    alerts: Annotated[list[DriftAlert], Field(max_length=64)] = []

    @model_validator(mode="after")
    def _shapes(self) -> Self:
        n, p = self.spec.n, self.spec.p
        for name, size in (("theta", p), ("theta_std", p), ("x_hat", n)):
            if getattr(self, name).shape != (size,):
                raise ValueError(f"{name}: expected shape ({size},), got "
                                 f"{getattr(self, name).shape}")
        if len(self.term_names) != p:
            raise ValueError(f"term_names: expected {p} names, got {len(self.term_names)}")
        return self


ErrorCode = Literal[
    "bad_payload",  # not decodable (bytes, encoding, types)
    "bad_shape",  # does not fit the plant's spec
    "not_finite",  # NaN or inf
    "over_limit",  # a limit of schemas.limits
    "unknown_plant",  # sample or query for a plant that is not registered
    "spec_conflict",  # register with a different spec and no replace
    "duplicate",  # seq ≤ last applied (dropped)
    "gap",  # seq jumped and the missing samples could not be recovered
    "numerical",  # the observer refused the step (NumericalError)
    "rate_limited",  # too many registrations / errors
    "internal",  # a bug in the service; please report
]


class ErrorReport(Message):
    """Why the service refused something: which field, what it expected, what it got."""

    code: ErrorCode
    message: Text
    plant_id: PlantId | None = None
    field: Text | None = None
    expected: Text | None = None
    received: Text | None = None
    seq: Seq | None = None


class ControlReply(Message):
    """Success reply to …/control/<verb>."""

    plant_id: PlantId
    verb: Literal["reset", "unregister"]
    ok: Literal[True] = True
    epoch: Seq


class ServiceStats(Message):
    """Counters of one service instance (…/service/<zid>/stats)."""

    zid: Text
    uptime_s: NonNegative
    plants: Seq
    samples_received: Seq
    samples_applied: Seq
    samples_rejected: Seq
    duplicates: Seq
    gaps: Seq
    unrecovered: Seq
    queue_depth: Seq
    queue_capacity: Seq
    queue_dropped: Seq
    params_published: Seq
    alerts_published: Seq
    errors_published: Seq
    samples_held: Seq  # behind a hole in a reorder buffer: neither applied nor a gap yet


MESSAGE_TYPES: dict[str, type[Message]] = {
    cls.__name__: cls
    for cls in (PlantSpec, Sample, SampleBatch, ParamUpdate, DriftAlert, ModelSnapshot,
                ErrorReport, ControlReply, ServiceStats)
}

