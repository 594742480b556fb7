"""The candidate-function library: which terms Ψ holds, and how they are evaluated.

The WyNDA observer identifies a model of the form

    x(k+1) = x(k) + Ψ(y(k), u(k)) θ,

    Ψ(y, u) = dt · blockdiag(φ_0(y, u), φ_1(y, u), …, φ_{n-1}(y, u))      shape (n, p)

where φ_i(y, u) is the row vector of candidate functions ("terms") of equation i (each equation
has its own term list), p = Σ_i len(φ_i), and θ (shape (p,)) is ordered equation by equation,
term by term. Because dt is folded into Ψ, θ is in physical continuous-time units: for the Lorenz
system, x1' = σ (x2 - x1) gives θ = (-σ, σ) on the terms ("x1", "x2") of equation 0.

Term grammar
------------
A term is a string in a small grammar, parsed by hand (never evaluated as code)::

    term    := "1" | factor ("*" factor)*
    factor  := VAR ["^" K]                       x1, x1^3
             | FUNC "(" VAR ")" ["^" K]          sin(x1), cos(x2)^2, abs(u)
             | VAR "/" VAR                       x3/x1
             | "(" VAR "/" VAR ")" ["^" K]       (x3/x1)^2
    FUNC    := "sin" | "cos" | "abs"
    K       := an integer from 1 to 8

VAR is one of the library's state or input names. Whitespace between tokens is ignored. A bare
ratio cannot take a power (``x3/x1^2`` is ambiguous; write ``(x3/x1)^2``), the two variables of a
ratio must differ, and "1" is only a whole term (coefficients are estimated, never written).

Canonical form
--------------
Each term is parsed into a tuple of factors ``(kind, variable indices, power)``; equal factors are
merged by adding their powers (``x1*x1`` is ``x1^2``; the merged power must still be ≤ 8) and the
factors are sorted: plain variables first, then ratios, then sin, cos, abs; within a kind by
variable index (states in order, then inputs). The canonical name prints the factors in that order,
joined by ``*``, with ``^k`` for k > 1: ``x2*x1^2`` becomes ``x1^2*x2``, ``sin(x2)*x1`` becomes
``x1*sin(x2)``, ``(x3/x1)^1`` becomes ``x3/x1``. Two spellings with the same canonical form are
duplicates. The library stores only canonical names, so ``to_dict`` sends canonical names.

Bit-reproducibility (part of the device ↔ service contract)
-----------------------------------------------------------
A device may either send Ψ itself or send y and u and let the service build Ψ. For the two to
agree bit for bit, every term is evaluated from its *canonical* form (not the spelling it was
written in) with IEEE-754 float64 arithmetic, in exactly this order:

1. the constant term "1" is exactly 1.0;
2. the base of a factor is the variable itself, ``num / den`` for a ratio (one division, before any
   power), or ``sin(v)``, ``cos(v)``, ``abs(v)`` as computed by numpy;
3. an integer power k is repeated multiplication from the left, b^k = ((b·b)·b)·…·b (k-1
   multiplications; never ``pow``), so b^3 is ``(b*b)*b``;
4. a product multiplies the factors' values from the left in canonical factor order:
   f1·f2·f3 = (f1*f2)*f3;
5. Ψ's nonzero entries are ``dt * φ`` (one multiplication per entry); every other entry is 0.0.

Apart from sin and cos, everything above (the ratio's division, the multiplications, abs) is
correctly rounded IEEE arithmetic and so identical on every platform that follows this order
(without fused multiply-add or flush-to-zero). sin and cos come from numpy (libm or numpy's own
SIMD kernels): identical within one platform and numpy build, not guaranteed across platforms; a
device on another platform that needs bit-identity for sin/cos terms should send Ψ itself.
Sub-expressions shared by several terms are computed once, which changes no value.

Errors
------
Every problem with a library spec or with the data given to evaluate it raises
:class:`schemas.errors.LibraryError` (argument, expected, received). :meth:`CandidateLibrary.
from_spec` and :meth:`CandidateLibrary.polynomial` always raise LibraryError. Constructing the
model directly (``CandidateLibrary(...)`` or ``model_validate``) goes through pydantic, which
wraps the LibraryError raised by the validators into a :class:`pydantic.ValidationError` (the
LibraryError is its first error's ``ctx["error"]``); wrong field *types* (a number where a name
belongs) are pydantic's own errors. Both exception types are ValueErrors.
"""

from __future__ import annotations

import itertools
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Annotated, Any, Final, NamedTuple, Self

import numpy as np
import numpy.typing as npt
from pydantic import (
    BaseModel,
    ConfigDict,
    Strict,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from schemas.errors import LibraryError

__all__ = ["CandidateLibrary", "default_names", "polynomial_terms"]

FloatArray = npt.NDArray[np.float64]
_Real = float | np.floating[Any] | np.integer[Any]

#: A state or input name.
NAME_PATTERN: Final = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,31}")
#: The function vocabulary, in canonical order. These words cannot be variable names.
FUNCTIONS: Final = ("sin", "cos", "abs")
#: Allowed integer powers.
MIN_POWER: Final = 1
MAX_POWER: Final = 8

_KIND_RANK: Final = {"var": 0, "ratio": 1, "sin": 2, "cos": 3, "abs": 4}
_TOKEN = re.compile(r"\s*(?:(?P<name>[A-Za-z_][A-Za-z0-9_]*)|(?P<int>[0-9]+)|(?P<op>[*/^()]))")

StrictName = Annotated[str, Strict()]


# --------------------------------------------------------------------------------------------
# Names
# --------------------------------------------------------------------------------------------


def default_names(prefix: str, count: int) -> tuple[str, ...]:
    """Return the 1-based default names ``(prefix1, prefix2, …, prefix{count})``.

    >>> default_names("x", 3)
    ('x1', 'x2', 'x3')
    """
    if not isinstance(prefix, str) or re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", prefix) is None:
        raise LibraryError("prefix", "an identifier such as 'x' or 'u'", repr(prefix))
    if isinstance(count, bool) or not isinstance(count, int) or count < 0:
        raise LibraryError("count", "an integer ≥ 0", repr(count))
    return tuple(f"{prefix}{i}" for i in range(1, count + 1))


def _check_names(names: Sequence[str], argument: str, taken: Sequence[str] = ()) -> None:
    """Raise LibraryError unless every name is valid, unique and not in ``taken``."""
    seen: set[str] = set(taken)
    for i, name in enumerate(names):
        where = f"{argument}[{i}]"
        if not isinstance(name, str) or NAME_PATTERN.fullmatch(name) is None:
            raise LibraryError(where, "a name matching [A-Za-z_][A-Za-z0-9_]{0,31}", repr(name))
        if name in FUNCTIONS:
            raise LibraryError(where, f"a name that is not a function name {FUNCTIONS}", repr(name))
        if name in seen:
            raise LibraryError(where, "a name not used by any other state or input", repr(name))
        seen.add(name)


# --------------------------------------------------------------------------------------------
# Parsing and canonicalisation
# --------------------------------------------------------------------------------------------


class _Factor(NamedTuple):
    """One factor of a term: ``kind`` in ("var", "ratio", "sin", "cos", "abs"), the indices of
    its variables (one, or (numerator, denominator) for a ratio) and its power."""

    kind: str
    args: tuple[int, ...]
    power: int


#: A parsed term: its factors in canonical order; () is the constant "1".
_Term = tuple[_Factor, ...]


class _TermSyntaxError(Exception):
    """Internal: why a term did not parse (turned into a LibraryError by the caller)."""


def _tokenize(text: str) -> list[tuple[str, str]]:
    tokens: list[tuple[str, str]] = []
    pos = 0
    end = len(text.rstrip())
    while pos < end:
        match = _TOKEN.match(text, pos)
        if match is None or match.end() == pos:
            raise _TermSyntaxError(f"no character {text[pos:].lstrip()[:1]!r}")
        kind = match.lastgroup
        assert kind is not None
        tokens.append((kind, match.group(kind)))
        pos = match.end()
    return tokens


class _Parser:
    """Recursive-descent parser of one term over the given variable names."""

    def __init__(self, text: str, variables: Mapping[str, int]) -> None:
        self.tokens = _tokenize(text)
        self.pos = 0
        self.variables = variables

    def _peek(self) -> tuple[str, str] | None:
        return self.tokens[self.pos] if self.pos < len(self.tokens) else None

    def _next(self, what: str) -> tuple[str, str]:
        tok = self._peek()
        if tok is None:
            raise _TermSyntaxError(f"{what}, but the term ended")
        self.pos += 1
        return tok

    def _expect_op(self, op: str) -> None:
        kind, value = self._next(f"{op!r}")
        if kind != "op" or value != op:
            raise _TermSyntaxError(f"{op!r} where {value!r} stands")

    def _variable(self) -> int:
        kind, value = self._next("a variable")
        if kind != "name":
            raise _TermSyntaxError(f"a variable where {value!r} stands")
        if value not in self.variables:
            if value in FUNCTIONS:
                raise _TermSyntaxError(f"{value!r} followed by '(' (it is a function)")
            raise _TermSyntaxError(f"a known variable, not {value!r}")
        return self.variables[value]

    def _power(self) -> int:
        tok = self._peek()
        if tok != ("op", "^"):
            return 1
        self.pos += 1
        kind, value = self._next("a power")
        if kind != "int":
            raise _TermSyntaxError(f"an integer power where {value!r} stands")
        power = int(value)
        if not MIN_POWER <= power <= MAX_POWER:
            raise _TermSyntaxError(f"a power from {MIN_POWER} to {MAX_POWER}, not {power}")
        return power

    def _ratio(self, num: int, den: int) -> _Factor:
        if num == den:
            raise _TermSyntaxError("a ratio of two different variables")
        return _Factor("ratio", (num, den), 1)

    def _factor(self) -> _Factor:
        kind, value = self._next("a factor")
        if kind == "op" and value == "(":
            num = self._variable()
            self._expect_op("/")
            den = self._variable()
            self._expect_op(")")
            return self._ratio(num, den)._replace(power=self._power())
        if kind == "name":
            if self._peek() == ("op", "("):
                if value not in FUNCTIONS:
                    raise _TermSyntaxError(f"a function among {FUNCTIONS}, not {value!r}")
                self.pos += 1
                arg = self._variable()
                self._expect_op(")")
                return _Factor(value, (arg,), self._power())
            self.pos -= 1
            var = self._variable()
            if self._peek() == ("op", "/"):
                self.pos += 1
                factor = self._ratio(var, self._variable())
                if self._peek() == ("op", "^"):
                    raise _TermSyntaxError("parentheses around a ratio raised to a power")
                return factor
            return _Factor("var", (var,), self._power())
        if kind == "int":
            raise _TermSyntaxError(f"'1' alone or a product of factors, not the number {value}")
        raise _TermSyntaxError(f"a factor where {value!r} stands")

    def term(self) -> _Term:
        if not self.tokens:
            raise _TermSyntaxError("a non-empty term")
        if self.tokens == [("int", "1")]:
            return ()
        factors = [self._factor()]
        while (tok := self._peek()) is not None:
            if tok != ("op", "*"):
                raise _TermSyntaxError(f"'*' or the end of the term where {tok[1]!r} stands")
            self.pos += 1
            factors.append(self._factor())
        return _canonical(factors)


def _canonical(factors: Sequence[_Factor]) -> _Term:
    """Merge equal factors (adding powers) and sort them in canonical order."""
    powers: dict[tuple[str, tuple[int, ...]], int] = {}
    for f in factors:
        key = (f.kind, f.args)
        powers[key] = powers.get(key, 0) + f.power
    merged = []
    for (kind, args), power in powers.items():
        if power > MAX_POWER:
            raise _TermSyntaxError(f"a combined power of at most {MAX_POWER}, not {power}")
        merged.append(_Factor(kind, args, power))
    merged.sort(key=lambda f: (_KIND_RANK[f.kind], f.args))
    return tuple(merged)


def _term_name(term: _Term, names: Sequence[str]) -> str:
    """The canonical name of a parsed term."""
    if not term:
        return "1"
    parts = []
    for f in term:
        suffix = f"^{f.power}" if f.power > 1 else ""
        if f.kind == "var":
            parts.append(f"{names[f.args[0]]}{suffix}")
        elif f.kind == "ratio":
            ratio = f"{names[f.args[0]]}/{names[f.args[1]]}"
            parts.append(f"({ratio}){suffix}" if suffix else ratio)
        else:
            parts.append(f"{f.kind}({names[f.args[0]]}){suffix}")
    return "*".join(parts)


def _term_expectation(states: Sequence[str], inputs: Sequence[str]) -> str:
    return (
        "a term such as 'x1', 'x1^2*x2', 'sin(x1)' or '(x3/x1)^2' over states "
        f"{tuple(states)!r} and inputs {tuple(inputs)!r}"
    )


def _parse_term(text: str, states: Sequence[str], inputs: Sequence[str], argument: str) -> _Term:
    """Parse one term; raise LibraryError(argument, …) if it is not in the grammar."""
    variables = {name: i for i, name in enumerate((*states, *inputs))}
    try:
        return _Parser(text, variables).term()
    except _TermSyntaxError as exc:
        raise LibraryError(
            argument, f"{exc} — {_term_expectation(states, inputs)}", repr(text)
        ) from None


def polynomial_terms(
    names: Sequence[str], degree: int, include_constant: bool = True
) -> tuple[str, ...]:
    """All monomials in ``names`` up to total ``degree``, in graded order.

    The constant "1" first (if ``include_constant``), then degree 1 in variable order, then
    degree 2 in lexicographic order of variable index pairs (x1^2, x1*x2, …, x2^2, …), and so on:
    degree d lists the index multisets i1 ≤ i2 ≤ … ≤ id lexicographically.

    >>> polynomial_terms(("x1", "x2"), 2)
    ('1', 'x1', 'x2', 'x1^2', 'x1*x2', 'x2^2')
    """
    if isinstance(names, str) or not isinstance(names, Sequence):
        raise LibraryError("names", "a sequence of variable names", repr(names))
    _check_names(names, "names")
    if isinstance(degree, bool) or not isinstance(degree, int) or not 0 <= degree <= MAX_POWER:
        raise LibraryError("degree", f"an integer from 0 to {MAX_POWER}", repr(degree))
    if not isinstance(include_constant, bool):
        raise LibraryError("include_constant", "True or False", repr(include_constant))
    terms: list[str] = ["1"] if include_constant else []
    for d in range(1, degree + 1):
        for combo in itertools.combinations_with_replacement(range(len(names)), d):
            factors = [_Factor("var", (i,), 1) for i in combo]
            terms.append(_term_name(_canonical(factors), names))
    return tuple(terms)


# --------------------------------------------------------------------------------------------
# Evaluation plan
# --------------------------------------------------------------------------------------------

_MUL, _DIV, _SIN, _COS, _ABS = range(5)
_FUNC_OP: Final = {"sin": _SIN, "cos": _COS, "abs": _ABS}


@dataclass(frozen=True, slots=True, eq=False)
class _Plan:
    """A compiled library: column operations on a (slots, K) scratch array.

    Slots 0 … V-1 hold the variables (states, then inputs), slot ``one_slot`` (if ≥ 0) holds
    1.0, and each op ``(code, out, a, b)`` writes ``slot[a] (op) slot[b]`` (or ``f(slot[a])``)
    into ``slot[out]``. Shared sub-expressions are computed once; every value is still produced
    by exactly the operation sequence of the module docstring. ``eq=False`` keeps pydantic's
    ``__eq__`` comparing the fields only.
    """

    n_vars: int
    n_slots: int
    one_slot: int
    ops: tuple[tuple[int, int, int, int], ...]
    term_slots: npt.NDArray[np.intp]
    #: (denominator variable, θ index of the first term dividing by it), in θ order.
    denominators: tuple[tuple[int, int], ...]
    eq_of_param: npt.NDArray[np.intp]
    param_index: npt.NDArray[np.intp]
    term_names: tuple[str, ...]
    qualified_names: tuple[str, ...]
    terms_per_equation: tuple[int, ...]
    slices: tuple[slice, ...]


def _compile(
    states: tuple[str, ...], inputs: tuple[str, ...], equations: tuple[tuple[str, ...], ...]
) -> _Plan:
    n_vars = len(states) + len(inputs)
    memo: dict[object, int] = {}
    ops: list[tuple[int, int, int, int]] = []
    n_slots = n_vars
    one_slot = -1

    def emit(key: object, code: int, a: int, b: int) -> int:
        nonlocal n_slots
        if key not in memo:
            ops.append((code, n_slots, a, b))
            memo[key] = n_slots
            n_slots += 1
        return memo[key]

    def base(f: _Factor) -> int:
        if f.kind == "var":
            return f.args[0]
        if f.kind == "ratio":
            return emit(("base", f.kind, f.args), _DIV, f.args[0], f.args[1])
        return emit(("base", f.kind, f.args), _FUNC_OP[f.kind], f.args[0], -1)

    def factor(f: _Factor) -> int:
        b = base(f)
        slot = b
        for k in range(2, f.power + 1):  # b^k = b^(k-1) * b
            slot = emit(("pow", f.kind, f.args, k), _MUL, slot, b)
        return slot

    term_slots: list[int] = []
    denominators: dict[int, int] = {}
    eq_of_param: list[int] = []
    qualified: list[str] = []
    flat: list[str] = []
    for i, eq in enumerate(equations):
        for j, name in enumerate(eq):
            term = _parse_term(name, states, inputs, f"equations[{i}][{j}]")
            theta_index = len(flat)
            if not term:
                if one_slot < 0:
                    one_slot = n_slots
                    n_slots += 1
                slot = one_slot
            else:
                slot = factor(term[0])
                for r in range(1, len(term)):  # f1*f2*f3 = (f1*f2)*f3
                    slot = emit(("prod", term[: r + 1]), _MUL, slot, factor(term[r]))
            for f in term:
                if f.kind == "ratio":
                    denominators.setdefault(f.args[1], theta_index)
            term_slots.append(slot)
            eq_of_param.append(i)
            flat.append(name)
            qualified.append(f"{states[i]}':{name}")
    sizes = tuple(len(eq) for eq in equations)
    starts = np.concatenate([[0], np.cumsum(sizes)]).tolist()
    return _Plan(
        n_vars=n_vars,
        n_slots=n_slots,
        one_slot=one_slot,
        ops=tuple(ops),
        term_slots=np.asarray(term_slots, dtype=np.intp),
        denominators=tuple(sorted(denominators.items(), key=lambda item: item[1])),
        eq_of_param=np.asarray(eq_of_param, dtype=np.intp),
        param_index=np.arange(len(flat), dtype=np.intp),
        term_names=tuple(flat),
        qualified_names=tuple(qualified),
        terms_per_equation=sizes,
        slices=tuple(slice(a, b) for a, b in itertools.pairwise(starts)),
    )


# --------------------------------------------------------------------------------------------
# Input validation
# --------------------------------------------------------------------------------------------


def _shape_text(shape: tuple[int | str, ...]) -> str:
    inner = ", ".join(str(s) for s in shape)
    return f"shape ({inner},)" if len(shape) == 1 else f"shape ({inner})"


def _as_float_array(value: object, argument: str, shape: tuple[int | str, ...]) -> FloatArray:
    """Convert to a float64 array of exactly ``shape`` (no broadcasting), all finite.

    ``shape`` entries that are strings (e.g. "K") accept any length.
    """
    expected = _shape_text(shape)
    try:
        arr = np.asarray(value)
    except (ValueError, TypeError):
        raise LibraryError(argument, f"a real array of {expected}", repr(value)) from None
    if arr.dtype.kind not in "iuf":
        raise LibraryError(
            argument, f"a real (integer or float) array of {expected}", f"dtype {arr.dtype}"
        )
    if arr.ndim != len(shape) or any(
        isinstance(want, int) and got != want for got, want in zip(arr.shape, shape, strict=True)
    ):
        raise LibraryError(argument, expected, _shape_text(arr.shape))
    out = np.asarray(arr, dtype=np.float64)
    finite = np.isfinite(out)
    if not finite.all():
        index = tuple(int(i) for i in np.argwhere(~finite)[0])
        where = ", ".join(str(i) for i in index)
        raise LibraryError(
            argument, "finite values", f"{float(out[index])!r} at {argument}[{where}]"
        )
    return out


def _check_dt(dt: object) -> float:
    if isinstance(dt, bool) or not isinstance(dt, int | float | np.integer | np.floating):
        raise LibraryError("dt", "a finite real number > 0", repr(dt))
    value = float(dt)
    if not (math.isfinite(value) and value > 0.0):
        raise LibraryError("dt", "a finite real number > 0", repr(dt))
    return value


# --------------------------------------------------------------------------------------------
# The library
# --------------------------------------------------------------------------------------------


class CandidateLibrary(BaseModel):
    """The candidate functions of every equation, and their evaluation into Ψ.

    Ψ(y, u) = dt · blockdiag(φ_0(y, u), …, φ_{n-1}(y, u)), shape (n, p), for the model
    x(k+1) = x(k) + Ψ θ; θ is ordered equation by equation, term by term.

    Fields:
        states: the state names (n ≥ 1). Omitted or None: ``"x1" … "xn"`` with
            n = len(equations).
        inputs: the input names (m ≥ 0), default none.
        equations: one non-empty term list per state; stored in canonical spelling.

    Names match ``[A-Za-z_][A-Za-z0-9_]{0,31}``, are unique across states and inputs and are
    not function names (sin, cos, abs). Every term may use every state and input.

    Construct with :meth:`from_spec` or :meth:`polynomial` to get :class:`LibraryError` for
    every problem; direct construction raises :class:`pydantic.ValidationError` (see the module
    docstring). Instances are immutable and hashable; the evaluation plan is compiled once, at
    construction.
    """

    model_config = ConfigDict(frozen=True, extra="forbid")

    states: tuple[StrictName, ...] = ()
    inputs: tuple[StrictName, ...] = ()
    equations: tuple[tuple[StrictName, ...], ...]

    # ---- validation -------------------------------------------------------------------------

    @model_validator(mode="before")
    @classmethod
    def _default_states(cls, data: Any) -> Any:
        if (
            isinstance(data, Mapping)
            and data.get("states") is None
            and isinstance(data.get("equations"), list | tuple)
        ):
            return {**data, "states": default_names("x", len(data["equations"]))}
        return data

    @field_validator("states")
    @classmethod
    def _check_states(cls, states: tuple[str, ...]) -> tuple[str, ...]:
        if not states:
            raise LibraryError(
                "states", "at least one state name (and one term list per state)", repr(states)
            )
        _check_names(states, "states")
        return states

    @field_validator("inputs")
    @classmethod
    def _check_inputs(cls, inputs: tuple[str, ...], info: ValidationInfo) -> tuple[str, ...]:
        _check_names(inputs, "inputs", taken=info.data.get("states", ()))
        return inputs

    @field_validator("equations")
    @classmethod
    def _check_equations(
        cls, equations: tuple[tuple[str, ...], ...], info: ValidationInfo
    ) -> tuple[tuple[str, ...], ...]:
        if "states" not in info.data or "inputs" not in info.data:
            return equations  # the names are wrong; that error is reported instead
        states: tuple[str, ...] = info.data["states"]
        inputs: tuple[str, ...] = info.data["inputs"]
        if len(equations) != len(states):
            raise LibraryError(
                "equations",
                f"{len(states)} term lists, one per state {states!r}",
                f"{len(equations)} term lists",
            )
        names = (*states, *inputs)
        canonical: list[tuple[str, ...]] = []
        for i, eq in enumerate(equations):
            if not eq:
                raise LibraryError(f"equations[{i}]", "a non-empty list of terms", repr(eq))
            seen: dict[str, int] = {}
            for j, text in enumerate(eq):
                name = _term_name(_parse_term(text, states, inputs, f"equations[{i}][{j}]"), names)
                if name in seen:
                    raise LibraryError(
                        f"equations[{i}][{j}]",
                        f"a term not already in equation {i} (equations[{i}][{seen[name]}] is "
                        f"the same term {name!r})",
                        repr(text),
                    )
                seen[name] = j
            canonical.append(tuple(seen))
        return tuple(canonical)

    @model_validator(mode="after")
    def _compile_now(self) -> Self:
        _ = self._plan
        return self

    @cached_property
    def _plan(self) -> _Plan:
        return _compile(self.states, self.inputs, self.equations)

    # ---- construction ------------------------------------------------------------------------

    @classmethod
    def from_spec(cls, spec: Mapping[str, Any]) -> Self:
        """Build from plain data ``{"states": [...], "inputs": [...], "equations": [[...]]}``.

        The inverse of :meth:`to_dict`. Every problem raises :class:`LibraryError`; pydantic's
        own errors (wrong types, unknown keys) become a LibraryError naming the first error's
        location (e.g. ``"states[0]"``), pydantic's message and the value received.
        """
        if not isinstance(spec, Mapping):
            raise LibraryError(
                "spec", "a mapping with keys 'states', 'inputs', 'equations'", repr(spec)
            )
        try:
            return cls.model_validate(dict(spec))
        except ValidationError as exc:
            raise _library_error(exc) from exc

    @classmethod
    def polynomial(
        cls,
        n_states: int,
        n_inputs: int = 0,
        degree: int = 2,
        include_constant: bool = True,
        state_names: Sequence[str] | None = None,
        input_names: Sequence[str] | None = None,
    ) -> Self:
        """Every equation gets all monomials in the states and inputs up to ``degree``.

        Terms in graded order (see :func:`polynomial_terms`). Default names are ``x1 … xn``
        and ``u1 … um``. The Lorenz library is ``polynomial(3)``: 10 terms per equation, p = 30.
        """
        for argument, value, low in (("n_states", n_states, 1), ("n_inputs", n_inputs, 0)):
            if isinstance(value, bool) or not isinstance(value, int) or value < low:
                raise LibraryError(argument, f"an integer ≥ {low}", repr(value))
        states = cls._names_arg(state_names, "state_names", "x", n_states)
        inputs = cls._names_arg(input_names, "input_names", "u", n_inputs)
        _check_names(states, "state_names")
        _check_names(inputs, "input_names", taken=states)
        terms = polynomial_terms((*states, *inputs), degree, include_constant)
        if not terms:
            raise LibraryError(
                "degree", "≥ 1 when include_constant is False (an equation needs a term)", "0"
            )
        return cls.from_spec({"states": states, "inputs": inputs, "equations": (terms,) * n_states})

    @staticmethod
    def _names_arg(
        names: Sequence[str] | None, argument: str, prefix: str, count: int
    ) -> tuple[str, ...]:
        if names is None:
            return default_names(prefix, count)
        if isinstance(names, str) or not isinstance(names, Sequence) or len(names) != count:
            raise LibraryError(argument, f"a sequence of {count} names", repr(names))
        return tuple(names)

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-able data (lists of strings); ``from_spec(lib.to_dict()) == lib``."""
        data = self.model_dump()
        return {
            "states": list(data["states"]),
            "inputs": list(data["inputs"]),
            "equations": [list(eq) for eq in data["equations"]],
        }

    def model_copy(self, *, update: Mapping[str, Any] | None = None, deep: bool = False) -> Self:
        """Copy; unlike pydantic's default, an ``update`` is validated (and recompiled)."""
        if update:
            return self.model_validate({**self.model_dump(), **update})
        return super().model_copy(deep=deep)

    # ---- sizes and names ---------------------------------------------------------------------

    @property
    def n_states(self) -> int:
        """n, the number of states (and equations)."""
        return len(self.states)

    @property
    def n_inputs(self) -> int:
        """m, the number of inputs."""
        return len(self.inputs)

    @property
    def n_params(self) -> int:
        """p, the number of parameters: the total number of terms."""
        return len(self._plan.term_names)

    @property
    def terms_per_equation(self) -> tuple[int, ...]:
        """The number of terms of each equation; sums to p."""
        return self._plan.terms_per_equation

    @property
    def term_names(self) -> tuple[str, ...]:
        """The canonical term names in θ order (length p)."""
        return self._plan.term_names

    @property
    def qualified_names(self) -> tuple[str, ...]:
        """Each θ entry as "<state>':<term>", e.g. "x2':x1" (length p)."""
        return self._plan.qualified_names

    @property
    def slices(self) -> tuple[slice, ...]:
        """The θ index range of each equation: θ[slices[i]] are equation i's coefficients."""
        return self._plan.slices

    # ---- evaluation --------------------------------------------------------------------------

    def features(self, Y: object, U: object = None) -> FloatArray:
        """φ for a batch: the (K, p) float64 array [φ_0(y_k, u_k), …, φ_{n-1}(y_k, u_k)].

        Args:
            Y: states, shape (K, n), real and finite.
            U: inputs, shape (K, m); required when m > 0, None or shape (K, 0) when m = 0.

        Not multiplied by dt. Raises LibraryError for wrong shapes (no broadcasting), non-real
        dtypes, non-finite values, a ratio denominator that is exactly 0, or a term that
        overflows float64.
        """
        Z = self._stack(Y, U, "Y", "U", batch=True)
        return self._evaluate(Z, "Y", "U", batch=True)

    def psi(self, y: object, u: object = None, *, dt: _Real) -> FloatArray:
        """Ψ(y, u) = dt · blockdiag(φ_0(y, u), …, φ_{n-1}(y, u)), shape (n, p), one sample.

        Args:
            y: states, shape (n,). u: inputs, shape (m,) (None or shape (0,) when m = 0).
            dt: the sample time, finite and > 0.

        Bit-identical to ``psi_batch(y[None], u[None], dt=dt)[0]`` (the same code path).
        """
        dt_value = _check_dt(dt)
        Z = self._stack(y, u, "y", "u", batch=False)
        out: FloatArray = self._psi(Z, dt_value, "y", "u", batch=False)[0]
        return out

    def psi_batch(self, Y: object, U: object = None, *, dt: _Real) -> FloatArray:
        """Ψ for a batch: shape (K, n, p); ``out[k] = psi(Y[k], U[k], dt=dt)``.

        Shapes as in :meth:`features`; dt finite and > 0.
        """
        dt_value = _check_dt(dt)
        Z = self._stack(Y, U, "Y", "U", batch=True)
        return self._psi(Z, dt_value, "Y", "U", batch=True)

    def _psi(
        self, Z: FloatArray, dt: float, y_name: str, u_name: str, *, batch: bool
    ) -> FloatArray:
        plan = self._plan
        F = self._evaluate(Z, y_name, u_name, batch=batch)
        out = np.zeros((Z.shape[0], self.n_states, len(plan.term_names)), dtype=np.float64)
        out[:, plan.eq_of_param, plan.param_index] = dt * F
        return out

    def _stack(self, y: object, u: object, y_name: str, u_name: str, *, batch: bool) -> FloatArray:
        """Validate and stack states and inputs into Z, shape (K, n + m)."""
        n, m = self.n_states, self.n_inputs
        if batch:
            Y = _as_float_array(y, y_name, ("K", n))
            K = Y.shape[0]
            u_shape: tuple[int | str, ...] = (K, m)
        else:
            Y = _as_float_array(y, y_name, (n,))[np.newaxis, :]
            K = 1
            u_shape = (m,)
        if u is None:
            if m > 0:
                raise LibraryError(
                    u_name, f"{_shape_text(u_shape)} (inputs {self.inputs!r})", "None"
                )
            return Y
        U = _as_float_array(u, u_name, u_shape).reshape(K, m)
        return np.concatenate([Y, U], axis=1) if m else Y

    def _evaluate(self, Z: FloatArray, y_name: str, u_name: str, *, batch: bool) -> FloatArray:
        """Run the plan on Z (K, n + m) → φ (K, p)."""
        plan = self._plan
        K = Z.shape[0]
        n = self.n_states
        for den, theta_index in plan.denominators:
            zero = Z[:, den] == 0.0
            if zero.any():
                k = int(np.argmax(zero))
                var_name, col = (
                    (self.states[den], den) if den < n else (self.inputs[den - n], den - n)
                )
                arg = y_name if den < n else u_name
                where = f"{arg}[{k}, {col}]" if batch else f"{arg}[{col}]"
                raise LibraryError(
                    plan.qualified_names[theta_index],
                    f"a nonzero denominator {var_name!r}",
                    f"{var_name} == 0.0 at {where}",
                )
        slots = np.empty((plan.n_slots, K), dtype=np.float64)
        slots[: plan.n_vars] = Z.T
        if plan.one_slot >= 0:
            slots[plan.one_slot] = 1.0
        with np.errstate(over="ignore", invalid="ignore", divide="ignore", under="ignore"):
            for code, out, a, b in plan.ops:
                if code == _MUL:
                    np.multiply(slots[a], slots[b], out=slots[out])
                elif code == _DIV:
                    np.divide(slots[a], slots[b], out=slots[out])
                elif code == _SIN:
                    np.sin(slots[a], out=slots[out])
                elif code == _COS:
                    np.cos(slots[a], out=slots[out])
                else:
                    np.abs(slots[a], out=slots[out])
        F = np.ascontiguousarray(slots[plan.term_slots].T)
        finite = np.isfinite(F)
        if not finite.all():
            k, col = (int(i) for i in np.argwhere(~finite)[0])
            raise LibraryError(
                plan.qualified_names[col],
                "a finite value (the term overflowed float64)",
                f"{float(F[k, col])!r} at sample {k}",
            )
        return F

    # ---- printing ----------------------------------------------------------------------------

    def equations_text(
        self, theta: object, *, threshold: float = 1e-3, precision: int = 3
    ) -> tuple[str, ...]:
        """One line per equation, e.g. ``"x2' = -84.000 x1 - 0.500 x2 + 1.000 u"``.

        Terms with |θ_j| < threshold are left out (an equation with none left prints
        ``"x2' = 0"``); the constant term prints as its number alone.

        Args:
            theta: θ̂, shape (p,), finite.
            threshold: finite, ≥ 0.
            precision: digits after the decimal point, 0 … 17.
        """
        values = _as_float_array(theta, "theta", (self.n_params,))
        if (
            isinstance(threshold, bool)
            or not isinstance(threshold, int | float | np.integer | np.floating)
            or not (math.isfinite(float(threshold)) and threshold >= 0)
        ):
            raise LibraryError("threshold", "a finite real number ≥ 0", repr(threshold))
        if (
            isinstance(precision, bool)
            or not isinstance(precision, int)
            or not 0 <= precision <= 17
        ):
            raise LibraryError("precision", "an integer from 0 to 17", repr(precision))
        lines = []
        for state, sl in zip(self.states, self.slices, strict=True):
            text = ""
            for name, c in zip(self.term_names[sl], values[sl].tolist(), strict=True):
                if abs(c) < threshold:
                    continue
                magnitude = f"{abs(c):.{precision}f}"
                body = magnitude if name == "1" else f"{magnitude} {name}"
                if not text:
                    text = f"-{body}" if c < 0 else body
                else:
                    text += f" - {body}" if c < 0 else f" + {body}"
            lines.append(f"{state}' = {text or '0'}")
        return tuple(lines)


def _library_error(exc: ValidationError) -> LibraryError:
    """The LibraryError behind a pydantic ValidationError (or one built from its first error)."""
    first = exc.errors()[0]
    cause = (first.get("ctx") or {}).get("error")
    if isinstance(cause, LibraryError):
        return cause
    argument = ""
    for part in first["loc"]:
        argument += f"[{part}]" if isinstance(part, int) else (f".{part}" if argument else part)
    expected = first["msg"]
    if first["type"] == "extra_forbidden":
        expected = f"only the keys {tuple(CandidateLibrary.model_fields)!r}"
    elif first["type"] == "missing":
        expected = "a value (the field is required)"
    received = "nothing" if first["type"] == "missing" else repr(first.get("input"))
    return LibraryError(argument or "spec", expected, received)
