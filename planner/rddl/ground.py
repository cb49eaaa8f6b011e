"""Stage 2, ``ground``: the lifted AST -> a ground task with non-fluents folded.

Quantifiers (forall/exists) and aggregations (sum/prod/avg/min/max) are expanded over the instance's objects,
non-fluents are replaced by their values (instance value, else the declared default) and the result is simplified
as it is built (``planner.rddl.expr``). Two things keep this fast on the large instances: conjunctions and
disjunctions are expanded with the parts that read only non-fluents first, so that a false guard such as
``FLOWS-INTO-CELL(?c, ?c2)`` stops the expansion of the rest; and every aggregation is memoized on the objects bound
to its free variables, so a sub-expression shared by many CPFs is expanded once.

Depth: chains of one associative operator are flattened when a node is decoded (``a + b - c + ...`` and ``a * b *
...``, which RDDL parses left-nested, with their terms in written order; conjunctions and disjunctions at any
nesting), so a sum of thousands of terms is one level. The nesting that remains is measured without recursion before
anything recursive walks an expression: deeper than ``MAX_DEPTH`` levels is an ``RDDLError`` naming the CPF, the
reward or the constraint, never a ``RecursionError``.

Naming rule for ground fluents (used by the wire protocol and the rddlsim bridge): ``fluent(obj1,obj2)``, or
``fluent`` for a fluent without parameters (``ground_name``); an enum value as an argument keeps its ``@``
(``slew(@east)``, as rddlsim writes it). Ground state and action fluents are sorted by (fluent name, object indices
in the instance's declaration order).

Enum and object values: an enum type ``{@a, @b}`` is a type whose objects are its values, so quantifiers and
parameters range over them like over objects. A state fluent or non-fluent whose range is an enum or object type is
one variable of that type's cardinality; its value is an ``EnumConst`` / the value index (declaration order of the
type). ``switch`` becomes a chain of if-then-else on ``==``; ``Discrete(type, @v : p, ...)`` one ``E.Discrete`` with a
probability per value (values not listed: 0), ``UnnormDiscrete`` the same with each weight divided by their sum.
Types are checked where values meet: both sides of ``==`` / ``~=``, the branches of an if-then-else, a CPF and its
fluent; arithmetic and ordering on enum values are errors.

Interm-fluents (boolean, enum- or object-valued): ground interm-fluent ``j`` is ``Fluent("state", n + j)``, ``n`` the
number of ground state fluents, ordered by the depth of what their CPFs read (0: no interm-fluent, else one more
than the deepest one read), ties by declared ``level``, name and objects: a topological order. Their CPFs
(``GroundTask.interm_cpfs``, of the same time slice, random draws allowed) read state fluents, action fluents and
earlier interm-fluents; state CPFs and the reward read them like state fluents. A cycle among them, or an
interm-fluent in a constraint or state invariant, is an error at its declaration.
"""

from __future__ import annotations

import itertools
import re
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
from pyRDDLGym.core.parser.expr import Expression

from planner.rddl import expr as E
from planner.rddl.errors import RDDLError, UnsupportedFeatureError
from planner.rddl.naming import ground_name
from planner.rddl.parse import ParsedRDDL, Source

_JUNCTIONS = {"^": "and", "&": "and", "|": "or"}
_AGGREGATIONS = {"sum": "+", "prod": "*", "avg": "avg", "maximum": "max", "minimum": "min", "forall": "and",
                 "exists": "or"}
_RANGES = ("bool", "int", "real")
# Deepest nesting compiled. The walks here take one Python frame per level; those of planner.rddl.expr over the
# ground expression (which keeps if-then-else, max, comparisons... nested) take up to three recursion counts per
# level: from a shallow stack the whole pipeline copes with about 330 levels (measured with nested max[]), so 200
# leaves some 400 of Python's default 1000 to the callers (a test runner, a daemon's request thread).
MAX_DEPTH = 200
_CHAINS = {"+": ("+", "-"), "-": ("+", "-"), "*": ("*",)}  # operator -> the operators its left-nested chain takes


@dataclass(frozen=True)
class GroundConstraint:
    """One ground state-action constraint or action precondition (``block`` names which); ``label`` is its RDDL
    source text (``file:line: text``). rddlsim treats both blocks alike: a legal action satisfies every one."""

    label: str
    expr: E.Expr
    block: str = "state-action-constraints"


@dataclass(frozen=True)
class GroundTask:
    """A ground planning task. ``cpfs[i]`` is the CPF expression of state fluent ``state_names[i]``.

    ``init_state``: one 0/1 value per state fluent; ``declared_invariants``: the domain's state-invariants as
    ground expression text; ``syntactic_parents[i]``: how many state fluents CPF i mentions before non-fluents
    are folded (quantifiers expanded over all objects), for comparison with the folded parent count;
    ``max_nondef_declared``: whether the instance bounds concurrency with a ``max-nondef-actions`` line (without one,
    or with ``pos-inf``, ``max_nondef_actions`` is the number of action fluents; ``instance_label`` locates the
    ``instance`` block that lacks it as ``file:line: text``); ``cardinality`` and
    ``value_names``: per state fluent, its number of values and, for an enum- or object-valued one, their names (``()``
    for a boolean; both empty when every state fluent is boolean); ``interm_names``, ``interm_cpfs`` and
    ``interm_values`` (value names, ``()`` for a boolean) of the ground interm-fluents in index order (``n + j``).
    """

    domain: str
    instance: str
    state_names: tuple[str, ...]
    action_names: tuple[str, ...]
    cpfs: tuple[E.Expr, ...]
    reward: E.Expr
    constraints: tuple[GroundConstraint, ...]
    declared_invariants: tuple[str, ...]
    init_state: tuple[int, ...]
    horizon: int
    discount: float
    max_nondef_actions: int
    domain_file: str
    instance_file: str
    syntactic_parents: tuple[int, ...] = ()
    max_nondef_declared: bool = True
    instance_label: str = ""
    cardinality: tuple[int, ...] = ()
    value_names: tuple[tuple[str, ...], ...] = ()
    interm_names: tuple[str, ...] = ()
    interm_cpfs: tuple[E.Expr, ...] = ()
    interm_values: tuple[tuple[str, ...], ...] = ()

    @property
    def cardinalities(self) -> np.ndarray:
        """``(n_state,)`` the number of values of every state fluent (2 for a boolean)."""
        if self.cardinality:
            return np.asarray(self.cardinality, dtype=np.int64)
        return np.full(len(self.state_names), 2, dtype=np.int64)


def ground(parsed: ParsedRDDL) -> GroundTask:
    """Ground ``parsed`` (not modified). Raises ``RDDLError`` / ``UnsupportedFeatureError``."""
    return _Grounder(parsed).task()


# ----------------------------------------------------------------------------------------------- helpers
def _block_statements(source: Source, keyword: str) -> list[str]:
    """The statements of block ``keyword { s1; s2; };`` as ``file:line: text`` labels (comments removed)."""
    text = source.code
    match = re.search(rf"(?<![\w\-]){re.escape(keyword)}\s*\{{", text)
    if not match:
        return []
    labels, depth, start = [], 0, match.end()
    for pos in range(match.end(), len(text)):
        ch = text[pos]
        if ch in "([{":
            depth += 1
        elif ch in ")]}":
            if depth == 0:
                break
            depth -= 1
        elif ch == ";" and depth == 0:
            line, _ = source.line_of(start + len(text[start:pos]) - len(text[start:pos].lstrip()))
            labels.append(f"{source.name}:{line}: {' '.join(text[start:pos].split())}")
            start = pos + 1
    return labels


class _Grounder:
    def __init__(self, parsed: ParsedRDDL) -> None:
        self.parsed = parsed
        self.domain = parsed.domain
        self.dsrc, self.isrc = parsed.domain_source, parsed.instance_source
        self.context = "the domain"
        self.pvars: dict[str, Any] = {}  # name -> pyRDDLGym's pvariable declaration
        for pvar in self.domain.pvariables:
            if pvar.name in self.pvars:
                raise self.dsrc.error(f"fluent {pvar.name} is declared twice", pvar.name, declared=True)
            self.pvars[pvar.name] = pvar
        self.objects = self._objects()
        self.object_type = {obj: t for t, objs in self.objects.items() for obj in objs}
        self.object_position = {obj: i for objs in self.objects.values() for i, obj in enumerate(objs)}
        self._check_fluent_kinds()
        self.nf_values = self._non_fluent_values()
        self.state_keys = self._ground_fluents("state-fluent")
        self.action_keys = self._ground_fluents("action-fluent")
        self.state_index = {key: i for i, key in enumerate(self.state_keys)}
        self.action_index = {key: i for i, key in enumerate(self.action_keys)}
        self.state_names = tuple(ground_name(n, objs) for n, objs in self.state_keys)
        # ground interm-fluents by (declared level, name, objects); ``task`` reorders them topologically
        self.interm_keys = sorted(self._ground_fluents("interm-fluent"),
                                  key=lambda key: (self.pvars[key[0]].level or 0, key[0]))
        self.interm_index = {key: i for i, key in enumerate(self.interm_keys)}
        self.action_names = tuple(ground_name(n, objs) for n, objs in self.action_keys)
        self._decoded: dict[int, tuple[Any, ...]] = {}
        self._free: dict[int, frozenset[str]] = {}
        self._static: dict[int, bool] = {}
        self._junction_split: dict[int, tuple[Any, tuple[Expression, ...]]] = {}
        self._memo: dict[tuple[int, tuple[str, ...]], E.Expr] = {}
        self._nf_arrays: dict[str, np.ndarray | None] = {}
        # caches keyed by id(node) are safe: ``parsed`` keeps every lifted node alive while grounding runs

    # ------------------------------------------------------------------------------- declarations
    def _objects(self) -> dict[str, tuple[str, ...]]:
        declared: dict[str, Any] = {}
        for name, value in self.domain.types:
            declared[name] = value
        given: dict[str, tuple[str, ...]] = {}
        nf = self.parsed.non_fluents
        src = self.isrc
        for tname, objs in (getattr(nf, "objects", None) or []):
            if tname not in declared:
                raise src.error(f"objects of type {tname!r}, which domain {self.domain.name} does not declare "
                                f"(its types: {', '.join(declared) or 'none'})", tname)
            if declared[tname] != "object":
                raise src.error(f"type {tname!r} is an enumeration in the domain; it cannot list objects", tname)
            if len(set(objs)) != len(objs):
                raise src.error(f"type {tname!r} lists an object twice", tname)
            given[tname] = tuple(objs)
        out: dict[str, tuple[str, ...]] = {}
        seen: dict[str, str] = {}
        for tname, value in declared.items():
            if value == "object":
                if tname not in given:
                    raise src.error(f"the instance lists no objects of type {tname!r}", self.parsed.instance.name)
                out[tname] = given[tname]
            else:
                out[tname] = tuple(value)
            for obj in out[tname]:
                if obj in seen:
                    raise src.error(f"object {obj!r} belongs to both {seen[obj]!r} and {tname!r}", obj)
                seen[obj] = tname
        return out

    def _check_fluent_kinds(self) -> None:
        for pvar in self.domain.pvariables:
            where = pvar.name
            if pvar.fluent_type in ("derived-fluent", "observ-fluent"):
                raise self._unsupported(f"{pvar.fluent_type}s", where)
            if pvar.fluent_type == "interm-fluent" and pvar.range in ("int", "real"):
                raise self._unsupported(f"{pvar.range}-valued interm-fluents (only bool, enum and object ranges are)",
                                        where)
            if pvar.range not in _RANGES and pvar.range not in self.objects:
                raise self.dsrc.error(f"fluent {pvar.name} has a range of undeclared type {pvar.range!r}", pvar.name,
                                      declared=True)
            if pvar.fluent_type == "action-fluent" and pvar.range != "bool":
                feature = ("enum/object-valued action-fluents" if pvar.range not in _RANGES
                           else f"non-boolean action-fluents ({pvar.range})")
                raise self._unsupported(feature, where)
            if pvar.fluent_type == "state-fluent" and pvar.range in ("int", "real"):
                raise self._unsupported(f"non-boolean state-fluents ({pvar.range}; only bool, enum and object "
                                        "ranges are)", where)
            if (pvar.fluent_type in ("state-fluent", "interm-fluent") and pvar.range in self.objects
                    and len(self.objects[pvar.range]) < 2):
                kind = pvar.fluent_type.replace("-", " ")
                raise self._unsupported(f"a {kind} whose type {pvar.range!r} has fewer than 2 values", where)
            if pvar.fluent_type == "action-fluent" and pvar.default is not False:
                raise self._unsupported("action fluents whose default is not false", where)
            for ptype in pvar.param_types or []:
                if ptype not in self.objects:
                    raise self.dsrc.error(f"fluent {pvar.name} has a parameter of undeclared type {ptype!r}",
                                          pvar.name, declared=True)

    def _unsupported(self, feature: str, where: str) -> UnsupportedFeatureError:
        located = self.dsrc.error("", where.split("(")[0], declared=True)
        return UnsupportedFeatureError(feature, where, located.file, located.line, located.fragment)

    def _ground_fluents(self, kind: str) -> list[tuple[str, tuple[str, ...]]]:
        keys: list[tuple[str, tuple[str, ...]]] = []
        for name in sorted(p.name for p in self.domain.pvariables if p.fluent_type == kind):
            types = self.pvars[name].param_types or []
            keys.extend((name, objs) for objs in itertools.product(*(self.objects[t] for t in types)))
        return keys

    def _check_args(self, src: Source, name: str, args: list[str] | None, kinds: tuple[str, ...],
                    section: str) -> tuple[str, ...]:
        pvar = self.pvars.get(name)
        if pvar is None:
            raise src.error(f"{section} sets {name!r}, which domain {self.domain.name} does not declare", name)
        if pvar.fluent_type not in kinds:
            raise src.error(f"{section} sets {name!r}, which is a {pvar.fluent_type}", name)
        given = tuple(args or ())
        types = pvar.param_types or []
        if len(given) != len(types):
            raise src.error(f"{section}: {name} takes {len(types)} argument(s), got {len(given)}", name)
        for obj, ptype in zip(given, types, strict=True):
            if self.object_type.get(obj) != ptype:
                what = ("unknown object" if obj not in self.object_type
                        else f"an object of type {self.object_type[obj]!r}")
                raise src.error(f"{section}: argument {obj!r} of {name} is {what}, expected type {ptype!r}", obj)
        return given

    def _non_fluent_values(self) -> dict[str, dict[tuple[str, ...], Any]]:
        values: dict[str, dict[tuple[str, ...], Any]] = {p.name: {} for p in self.domain.pvariables
                                                         if p.fluent_type == "non-fluent"}
        for (name, args), value in (getattr(self.parsed.non_fluents, "init_non_fluent", None) or []):
            objs = self._check_args(self.isrc, name, args, ("non-fluent",), "non-fluents")
            values[name][objs] = self._value(self.isrc, name, self.pvars[name].range, value, "non-fluents")
        return values

    def _value(self, src: Source, name: str, range_type: str, value: Any, section: str) -> bool | float | str:
        """``value`` given for fluent ``name`` of range ``range_type``, checked: a bool, a float, or for an enum or
        object range the value's name (``@high``, ``c1``)."""
        if range_type in self.objects:
            if not isinstance(value, str) or value not in self.objects[range_type]:
                raise src.error(f"{section}: value {value!r} of {name} is not a value of type {range_type!r} (its "
                                f"values: {', '.join(self.objects[range_type])})", name)
            return value
        if isinstance(value, str):
            raise src.error(f"{section}: value {value!r} of {name} is not a {range_type}", name)
        if range_type == "bool" and not isinstance(value, bool):
            raise src.error(f"{section}: value {value!r} of {name} is not a bool", name)
        if range_type != "bool" and isinstance(value, bool):
            raise src.error(f"{section}: value {value!r} of {name} is not a {range_type}", name)
        if range_type == "int" and not float(value).is_integer():
            raise src.error(f"{section}: value {value!r} of {name} is not an int", name)
        return value if isinstance(value, bool) else float(value)

    def _init_state(self) -> tuple[int, ...]:
        init = []
        for name, _ in self.state_keys:
            pvar = self.pvars[name]
            if pvar.range == "bool":
                if not isinstance(pvar.default, bool):
                    raise self.dsrc.error(f"state fluent {name} needs a bool default", name, declared=True)
                init.append(int(pvar.default))
            else:
                default = self._value(self.dsrc, name, pvar.range, pvar.default, "default")
                init.append(self.object_position[str(default)])
        for (name, args), value in (getattr(self.parsed.instance, "init_state", None) or []):
            objs = self._check_args(self.isrc, name, args, ("state-fluent",), "init-state")
            given = self._value(self.isrc, name, self.pvars[name].range, value, "init-state")
            init[self.state_index[(name, objs)]] = (self.object_position[given] if isinstance(given, str)
                                                    else int(given))
        return tuple(init)

    def _state_types(self) -> tuple[tuple[int, ...], tuple[tuple[str, ...], ...]]:
        """Cardinality and value names of every ground state fluent (both empty when all are boolean)."""
        ranges = [self.pvars[name].range for name, _ in self.state_keys]
        if all(r == "bool" for r in ranges):
            return (), ()
        names = tuple(() if r == "bool" else self.objects[r] for r in ranges)
        return tuple(len(v) if v else 2 for v in names), names

    # ------------------------------------------------------------------------------- the task
    def task(self) -> GroundTask:
        inst = self.parsed.instance
        horizon = getattr(inst, "horizon", None)
        if horizon is None:
            raise self.isrc.error(f"instance {inst.name} has no horizon", inst.name)
        if not isinstance(horizon, int):
            raise UnsupportedFeatureError("a horizon other than a positive integer (terminate-when)", inst.name,
                                          self.isrc.name)
        if horizon < 1:
            raise self.isrc.error(f"horizon {horizon} must be at least 1", "horizon")
        discount = getattr(inst, "discount", None)
        discount = 1.0 if discount is None else float(discount)
        if not 0.0 < discount <= 1.0:
            raise self.isrc.error(f"discount {discount} is outside (0, 1]", "discount")
        max_nondef = getattr(inst, "max_nondef_actions", None)
        bounded = max_nondef is not None and max_nondef != "pos-inf"
        max_nondef = int(max_nondef) if max_nondef is not None and bounded else len(self.action_keys)
        if max_nondef < 1:
            raise self.isrc.error("max-nondef-actions must be at least 1", "max-nondef-actions")
        cpf_of = self._cpf_table()
        for name, (_, body) in sorted(cpf_of.items()):
            self.context = f"{name}'"
            self._check_depth(body)
        self.context = "reward"
        self._check_depth(self.domain.reward)
        interm_cpfs = self._interm_cpfs(cpf_of)
        cpfs, syntactic = [], []
        for name, objs in self.state_keys:
            params, body = cpf_of[name]
            self.context = ground_name(name + "'", objs)
            cpf = self._ground(body, dict(zip(params, objs, strict=True)))
            self._check_cpf_type(name, cpf)
            cpfs.append(cpf)
            syntactic.append(len(self._mentioned_states(body, {p: (o,) for p, o in zip(params, objs, strict=True)})))
        self.context = "reward"
        reward = self._ground(self.domain.reward, {})
        if self.domain.terminals:
            raise self._unsupported("termination blocks", self.domain.name)
        constraints = []
        for block, lifted_list in (("state-action-constraints", self.domain.constraints),
                                   ("action-preconditions", self.domain.preconds)):
            labels = _block_statements(self.dsrc, block)
            for k, lifted in enumerate(lifted_list or []):
                label = labels[k] if k < len(labels) else f"{block} statement {k + 1}"
                self.context = label
                self._check_depth(lifted)
                constraints.append(GroundConstraint(label, self._no_interm(self._ground(lifted, {}), block), block))
        invariants = []
        for lifted in self.domain.invariants or []:
            self.context = "state-invariants"
            self._check_depth(lifted)
            invariant = self._no_interm(self._ground(lifted, {}), "state-invariants")
            invariants.append(E.to_text(invariant, self.state_names, self.action_names))
        cardinality, value_names = self._state_types()
        found = re.search(rf"(?<![\w\-])instance\s+{re.escape(inst.name)}\s*\{{", self.isrc.code)
        line, text = self.isrc.line_of(found.start()) if found else (0, "")
        return GroundTask(
            cardinality=cardinality, value_names=value_names,
            domain=self.domain.name, instance=inst.name, state_names=self.state_names,
            action_names=self.action_names, cpfs=tuple(cpfs), reward=reward, constraints=tuple(constraints),
            declared_invariants=tuple(invariants), init_state=self._init_state(), horizon=horizon,
            discount=discount, max_nondef_actions=max_nondef, max_nondef_declared=bounded, domain_file=self.dsrc.name,
            instance_file=self.isrc.name, syntactic_parents=tuple(syntactic),
            instance_label=f"{self.isrc.name}:{line}: {text.strip()}" if found else "",
            interm_names=tuple(ground_name(n, objs) for n, objs in self.interm_keys), interm_cpfs=interm_cpfs,
            interm_values=tuple(self.objects.get(self.pvars[n].range, ()) for n, _ in self.interm_keys))

    def _interm_cpfs(self, cpf_of: dict[str, tuple[list[str], Expression]]) -> tuple[E.Expr, ...]:
        """The ground CPFs of the interm-fluents, which are put in a topological order of what they read: by depth
        (the longest chain of interm-fluents below one), then in the order of ``interm_keys``; ``RDDLError`` at the
        declaration of one on a cycle."""
        n = len(self.state_keys)

        def ground_all() -> list[E.Expr]:
            out = []
            for name, objs in self.interm_keys:
                params, body = cpf_of[name]
                self.context = ground_name(name, objs)
                cpf = self._ground(body, dict(zip(params, objs, strict=True)))
                self._check_cpf_type(name, cpf)
                out.append(cpf)
            return out

        cpfs = ground_all()
        reads = [{p - n for p in E.fluents(cpf, "state") if p >= n} for cpf in cpfs]
        depth: dict[int, int] = {}  # 0: reads no interm-fluent, else 1 + the deepest one it reads
        while len(depth) < len(cpfs):
            ready = [j for j in range(len(cpfs)) if j not in depth and reads[j] <= depth.keys()]
            if not ready:
                j = min(j for j in range(len(cpfs)) if j not in depth)
                raise self.dsrc.error(f"interm-fluent {ground_name(*self.interm_keys[j])} is on a cycle of "
                                      "interm-fluents that read each other", self.interm_keys[j][0], declared=True)
            for j in ready:
                depth[j] = 1 + max((depth[q] for q in reads[j]), default=-1)
        order = sorted(range(len(cpfs)), key=lambda j: (depth[j], j))
        if order == sorted(order):
            return tuple(cpfs)
        self.interm_keys = [self.interm_keys[j] for j in order]
        self.interm_index = {key: i for i, key in enumerate(self.interm_keys)}
        self._memo.clear()  # grounded aggregates hold the old indices
        return tuple(ground_all())

    def _no_interm(self, expr: E.Expr, where: str) -> E.Expr:
        """``expr``, or ``UnsupportedFeatureError`` at the declaration of an interm-fluent it reads."""
        n = len(self.state_keys)
        read = [p - n for p in E.fluents(expr, "state") if p >= n]
        if read:
            raise self._unsupported(f"an interm-fluent in {where}", self.interm_keys[read[0]][0])
        return expr

    def _cpf_table(self) -> dict[str, tuple[list[str], Expression]]:
        table: dict[str, tuple[list[str], Expression]] = {}
        _, cpfs = self.domain.cpfs
        for cpf in cpfs:
            primed, params = cpf.pvar[1]
            name = primed.rstrip("'")
            pvar = self.pvars.get(name)
            kind = (pvar.fluent_type, primed.endswith("'")) if pvar is not None else None
            if pvar is None or kind not in (("state-fluent", True), ("interm-fluent", False)):
                raise self.dsrc.error(f"CPF {primed} does not define a next-state fluent or an interm-fluent", primed)
            params = list(params or [])
            if len(params) != pvar.arity or len(set(params)) != len(params):
                raise self.dsrc.error(f"CPF {primed} must have {pvar.arity} distinct parameters", primed)
            if name in table:
                raise self.dsrc.error(f"fluent {name} has two CPFs", primed)
            table[name] = (params, cpf.expr)
        missing = sorted({n for n, _ in self.state_keys} - set(table))
        if missing:
            raise self.dsrc.error(f"state fluent {missing[0]} has no CPF", missing[0])
        missing = sorted({n for n, _ in self.interm_keys} - set(table))
        if missing:
            raise self.dsrc.error(f"interm-fluent {missing[0]} has no CPF", missing[0], declared=True)
        return table

    # ------------------------------------------------------------------------------- value types
    def _value_type(self, expr: E.Expr) -> str | None:
        """The enum or object type of the values of ``expr``, or None for a boolean or numeric expression."""
        while True:
            if isinstance(expr, (E.EnumConst, E.Discrete)):
                return expr.type
            if isinstance(expr, E.Fluent):
                if expr.kind != "state":
                    return None
                n = len(self.state_keys)
                key = self.state_keys[expr.index] if expr.index < n else self.interm_keys[expr.index - n]
                rng = self.pvars[key[0]].range
                return rng if rng in self.objects else None
            if isinstance(expr, E.KronDelta):
                expr = expr.value
            elif isinstance(expr, E.IfThenElse):
                expr = expr.then
            else:
                return None

    def _check_cpf_type(self, name: str, cpf: E.Expr) -> None:
        rng = self.pvars[name].range
        expected = rng if rng in self.objects else None
        found = self._value_type(cpf)
        if found != expected:
            shown = f"a value of type {found!r}" if found else "a bool or number"
            raise self._error(f"the CPF gives {shown}, but {name} has range {rng!r}")

    def _check_operands(self, op: str, args: list[E.Expr]) -> None:
        """``==`` / ``~=`` need operands of one type; other operators take no enum or object values."""
        types = [self._value_type(a) for a in args]
        if not any(types):
            return
        if op in ("==", "~="):
            if types[0] != types[1]:
                shown = [f"type {t!r}" if t else "a bool or number" for t in types]
                raise self._error(f"{op} compares {shown[0]} with {shown[1]}")
            return
        raise self._error(f"operator {op} applied to a value of type {next(t for t in types if t)!r} (enum and object "
                          "values can only be compared with == and ~=)")

    def _enum_const(self, obj: str) -> E.EnumConst:
        tname = self.object_type[obj]
        return E.EnumConst(self.object_position[obj], obj, tname)

    # ------------------------------------------------------------------------------- expressions
    def _error(self, message: str) -> RDDLError:
        return self.dsrc.error(f"{message} (in {self.context})", self.context.split("(")[0])

    def _decode(self, node: Expression) -> tuple[Any, ...]:
        """``(kind, ...)`` of a lifted node, cached: pyRDDLGym's ``etype`` is too slow to recompute."""
        key = id(node)
        found = self._decoded.get(key)
        if found is not None:
            return found
        etype, args = node.etype, node.args
        group, op = etype
        if group == "constant":
            out: tuple[Any, ...] = ("const", E.Const(args if isinstance(args, bool) else float(args)))
        elif group == "pvar":
            name, params = args
            out = ("pvar", name, tuple(self._param(p) for p in (params or [])))
        elif group == "relational" and op in ("==", "~=") and all(self._object_term(a) for a in args):
            out = ("objcmp", op == "==", self._object_term(args[0]), self._object_term(args[1]))
        elif group == "arithmetic" and op in ("+", "-") and len(args) == 2:
            out = ("sum", tuple(_chain(node, _CHAINS[op])))
        elif group == "arithmetic" and op == "*":
            out = ("apply", op, tuple(part for part, _ in _chain(node, _CHAINS[op])))
        elif group in ("arithmetic", "relational"):
            out = ("apply", op, tuple(args))
        elif group == "boolean":
            if op in _JUNCTIONS:
                out = ("junction", _JUNCTIONS[op], tuple(_junction_parts(node, _JUNCTIONS[op])))
            else:
                out = ("apply", {"~": "not"}.get(op, op), tuple(args))
        elif group == "aggregation" and op in _AGGREGATIONS:
            typed = [a[1] for a in args[:-1]]
            for _var, tname in typed:
                if tname not in self.objects:
                    raise self._error(f"quantifier over undeclared type {tname!r}")
            out = ("aggregate", _AGGREGATIONS[op], tuple(typed), args[-1])
        elif group == "func" and (op in E.FUNCTIONS or op in ("min", "max")):
            arity = E.FUNCTIONS[op][0] if op in E.FUNCTIONS else 2
            if len(args) != arity:
                raise self._error(f"function {op} takes {arity} argument(s), got {len(args)}")
            out = ("apply", op, tuple(args))
        elif group == "control" and op == "if":
            out = ("if", *args)
        elif group == "control" and op == "switch":
            out = self._decode_switch(args)
        elif group == "randomvar" and op in ("Bernoulli", "KronDelta"):
            out = (op, args[0])
        elif group == "randomvar" and op in ("Discrete", "UnnormDiscrete"):
            (_, tname), *cases = args
            if tname not in self.objects:
                raise self._error(f"{op} over undeclared type {tname!r}")
            if any(isinstance(e, str) for _, (_, e) in cases):  # pyRDDLGym's grammar takes it first, rddlsim last
                raise self._unsupported(f"{op} with an 'otherwise' probability", self.context)
            out = ("Discrete", tname, tuple(self._case_value(v) for _, (v, _) in cases),
                   tuple(e for _, (_, e) in cases), op == "UnnormDiscrete")
        elif group == "randomvar":
            raise self._unsupported(f"non-Bernoulli distributions ({op})", self.context)
        else:
            raise self._unsupported(f"{group} {op}".replace("_", " "), self.context)
        self._decoded[key] = out
        return out

    def _case_value(self, item: Any) -> str:
        """The enum value or object a ``case`` / ``Discrete`` entry names."""
        if isinstance(item, Expression) and item.etype[0] == "pvar" and not item.args[1]:
            item = item.args[0]
        if not isinstance(item, str) or item not in self.object_type:
            raise self._error(f"case {item!r} is not an enum value or object")
        return item

    def _decode_switch(self, args: Any) -> tuple[Any, ...]:
        """``("switch", predicate, case values, case expressions, default expression or None)``."""
        pred, *cases = args
        values, exprs, default = [], [], None
        for kind, item in cases:
            if kind == "default":
                if default is not None:
                    raise self._error("switch with two default cases")
                default = item
            else:
                value, expr = item
                values.append(self._case_value(value))
                exprs.append(expr)
        if len(set(values)) != len(values):
            raise self._error("switch with a repeated case")
        return ("switch", pred, tuple(values), tuple(exprs), default)

    def _object_term(self, node: Any) -> str | None:
        """The variable (``?s``) or object constant that ``node`` denotes, or None if it is something else."""
        if isinstance(node, Expression) and node.etype[0] == "pvar" and not node.args[1]:
            name = node.args[0]
            if name.startswith("?") or name in self.object_type:
                return name
        return None

    def _param(self, item: Any) -> str:
        if isinstance(item, str):
            if item.startswith("@") and item not in self.object_type:
                raise self._error(f"unknown enum value {item!r} as an argument")
            return item
        if isinstance(item, Expression) and item.etype[0] == "pvar" and not item.args[1]:
            obj = item.args[0]
            if obj in self.object_type:
                return obj
            if obj not in self.pvars:
                raise self._error(f"unknown object {obj!r} as an argument")
        raise self._unsupported("nested fluents as arguments", self.context)

    def _check_depth(self, root: Expression) -> None:
        """``RDDLError`` (in ``self.context``) if ``root`` nests deeper than ``MAX_DEPTH`` decoded levels; iterative,
        so that the recursive walks after it never meet an expression deeper than they can take."""
        stack = [(root, 1)]
        while stack:
            node, depth = stack.pop()
            if depth > MAX_DEPTH:
                raise self._error(f"the expression is nested more than {MAX_DEPTH} levels deep (long sums, products, "
                                  "conjunctions and disjunctions count as one level); split it into smaller parts")
            try:
                decoded = self._decode(node)
            except RDDLError:
                continue  # reported when grounding reaches it, naming the ground fluent; nothing deeper is walked
            stack.extend((child, depth + 1) for child in _children(decoded))

    def _split_junction(self, node: Expression, parts: tuple[Expression, ...]) -> tuple[Any, tuple[Expression, ...]]:
        """The parts of a conjunction/disjunction that read only non-fluents (with their free variables, sorted),
        and the others; cached."""
        key = id(node)
        found = self._junction_split.get(key)
        if found is None:
            statics = tuple((p, tuple(sorted(self._free_vars(p)))) for p in parts if self._is_static(p))
            found = (statics, tuple(p for p in parts if not self._is_static(p)))
            self._junction_split[key] = found
        return found

    def _is_static(self, node: Expression) -> bool:
        """True if ``node`` reads no state or action fluent and draws nothing (so it grounds to a constant)."""
        key = id(node)
        if key not in self._static:
            decoded = self._decode(node)
            kind = decoded[0]
            if kind == "pvar":
                pvar = self.pvars.get(decoded[1])
                value = (pvar is not None and pvar.fluent_type == "non-fluent") or (
                    not decoded[2] and (decoded[1].startswith("?") or decoded[1] in self.object_type))
            elif kind in ("Bernoulli", "KronDelta", "Discrete"):
                value = False
            else:
                value = True
                for child in _children(decoded):
                    if not self._is_static(child):
                        value = False
                        break
            self._static[key] = value
        return self._static[key]

    def _free_vars(self, node: Any) -> frozenset[str]:
        key = id(node)
        found = self._free.get(key)
        if found is not None:
            return found
        decoded = self._decode(node)
        kind = decoded[0]
        if kind == "const":
            out: frozenset[str] = frozenset()
        elif kind == "pvar":
            out = frozenset(p for p in decoded[2] if p.startswith("?"))
            if decoded[1].startswith("?"):
                out |= {decoded[1]}
        elif kind == "aggregate":
            out = self._free_vars(decoded[3]) - {v for v, _ in decoded[2]}
        elif kind == "objcmp":
            out = frozenset(t for t in decoded[2:] if t.startswith("?"))
        else:
            found_vars: set[str] = set()
            for child in _children(decoded):
                found_vars |= self._free_vars(child)
            out = frozenset(found_vars)
        self._free[key] = out
        return out

    def _ground(self, node: Expression, binding: dict[str, str]) -> E.Expr:
        decoded = self._decode(node)
        kind = decoded[0]
        if kind == "const":
            return decoded[1]
        if kind == "pvar":
            return self._ground_pvar(decoded[1], decoded[2], binding)
        if kind == "junction":
            op = decoded[1]
            statics, dynamics = self._split_junction(node, decoded[2])
            absorbing = op == "or"
            for part, free in statics:  # non-fluent guards: constants, memoized on the objects they read
                key = (id(part), tuple(binding[v] for v in free))
                guard = self._memo.get(key)
                if guard is None:
                    guard = self._ground(part, binding)
                    self._memo[key] = guard
                if bool(guard.value) == absorbing:  # type: ignore[union-attr]
                    return guard
            return self._ground_junction(op, dynamics, binding)
        if kind == "apply":
            args = []
            for arg in decoded[2]:  # loops, not comprehensions: one Python frame per level of nesting
                args.append(self._ground(arg, binding))
            self._check_operands(decoded[1], args)
            return E.apply(decoded[1], args)
        if kind == "sum":
            terms = []
            for part, negated in decoded[1]:
                term = self._ground(part, binding)
                terms.append(E.apply("neg", (term,)) if negated else term)
            self._check_operands("+", terms)
            return E.apply("+", terms)
        if kind == "objcmp":
            try:
                left, right = (binding[t] if t.startswith("?") else t for t in decoded[2:])
            except KeyError as exc:
                raise self._error(f"variable {exc.args[0]} is not bound") from None
            return E.Const((left == right) == decoded[1])
        if kind == "aggregate":
            return self._ground_aggregate(node, decoded, binding)
        if kind == "if":
            cond = self._ground(decoded[1], binding)
            if isinstance(cond, E.KronDelta):  # also a Bernoulli whose probability folded to 0 or 1
                cond = cond.value
            if isinstance(cond, E.Const):
                return self._ground(decoded[2] if bool(cond.value) else decoded[3], binding)
            return self._if(cond, self._ground(decoded[2], binding), self._ground(decoded[3], binding))
        if kind == "switch":
            return self._ground_switch(decoded, binding)
        if kind == "Discrete":
            return self._ground_discrete(decoded, binding)
        if kind == "Bernoulli":
            return E.bernoulli(self._ground(decoded[1], binding))
        return E.kron_delta(self._ground(decoded[1], binding))

    def _if(self, cond: E.Expr, then: E.Expr, other: E.Expr) -> E.Expr:
        """``E.if_then_else`` with both branches of one value type."""
        types = (self._value_type(then), self._value_type(other))
        if types[0] != types[1]:
            shown = [f"a value of type {t!r}" if t else "a bool or number" for t in types]
            raise self._error(f"the branches of an if-then-else or switch give {shown[0]} and {shown[1]}")
        return E.if_then_else(cond, then, other)

    def _ground_switch(self, decoded: tuple[Any, ...], binding: dict[str, str]) -> E.Expr:
        _, pred, values, exprs, default = decoded
        subject = self._ground(pred, binding)
        tname = self._value_type(subject)
        if tname is None:
            raise self._error("switch on a value that is not of an enum or object type")
        for value in values:
            if self.object_type[value] != tname:
                raise self._error(f"switch on type {tname!r} has case {value!r} of type {self.object_type[value]!r}")
        if default is None and len(values) != len(self.objects[tname]):
            missing = [v for v in self.objects[tname] if v not in values]
            raise self._error(f"switch on type {tname!r} has no default and no case for {', '.join(missing)}")
        cases = list(zip(values, exprs, strict=True))
        if default is None:
            result = self._ground(cases.pop()[1], binding)
        else:
            result = self._ground(default, binding)
        for value, expr in reversed(cases):
            cond = E.apply("==", (subject, self._enum_const(value)))
            if isinstance(cond, E.Const):
                if bool(cond.value):
                    result = self._ground(expr, binding)
                continue
            result = self._if(cond, self._ground(expr, binding), result)
        return result

    def _ground_discrete(self, decoded: tuple[Any, ...], binding: dict[str, str]) -> E.Expr:
        _, tname, values, exprs, unnormalized = decoded
        if len(set(values)) != len(values):
            raise self._error(f"Discrete({tname}, ...) lists a value twice")
        probs: list[E.Expr] = [E.ZERO] * len(self.objects[tname])
        for value, expr in zip(values, exprs, strict=True):
            if self.object_type[value] != tname:
                raise self._error(f"Discrete({tname}, ...) lists {value!r}, a value of type "
                                  f"{self.object_type[value]!r}")
            prob = self._ground(expr, binding)
            self._check_operands("Discrete", [prob])
            probs[self.object_position[value]] = prob
        if unnormalized:
            total = E.apply("+", probs)
            probs = [E.apply("/", (p, total)) for p in probs]
        return E.Discrete(tname, tuple(probs))

    def _mentioned_states(self, node: Expression, scope: dict[str, tuple[str, ...]]) -> set[int]:
        """State fluents that ``node`` mentions with every quantified variable ranging over all its objects
        (no folding): the parent set a grounder without non-fluent folding would produce."""
        decoded = self._decode(node)
        kind = decoded[0]
        if kind == "pvar":
            pvar = self.pvars.get(decoded[1])
            if pvar is None or pvar.fluent_type != "state-fluent":
                return set()
            choices = [scope[p] if p.startswith("?") else (p,) for p in decoded[2]]
            return {self.state_index[(decoded[1], objs)] for objs in itertools.product(*choices)}
        if kind == "aggregate":
            inner = {**scope, **{v: self.objects[t] for v, t in decoded[2]}}
            return self._mentioned_states(decoded[3], inner)
        mentioned: set[int] = set()
        for child in _children(decoded):
            mentioned |= self._mentioned_states(child, scope)
        return mentioned

    def _ground_junction(self, op: str, parts: tuple[Expression, ...], binding: dict[str, str]) -> E.Expr:
        absorbing = op == "or"
        out = []
        for part in parts:
            g = self._ground(part, binding)
            if isinstance(g, E.Const) and bool(g.value) == absorbing:
                return g
            out.append(g)
        return E.apply(op, out)

    def _ground_pvar(self, name: str, params: tuple[str, ...], binding: dict[str, str]) -> E.Expr:
        if name.startswith("?") and not params:
            if name not in binding:
                raise self._error(f"variable {name} is not bound")
            return self._enum_const(binding[name])
        if name in self.object_type and name not in self.pvars and not params:
            return self._enum_const(name)
        pvar = self.pvars.get(name)
        if pvar is None:
            if name.endswith("'") and name[:-1] in self.pvars:
                raise self._unsupported("next-state fluents inside expressions", self.context)
            if name.startswith("@"):
                raise self._error(f"unknown enum value {name!r}")
            raise self._error(f"unknown fluent {name!r}")
        if len(params) != pvar.arity:
            raise self._error(f"{name} takes {pvar.arity} argument(s), got {len(params)}")
        try:
            objs = tuple(binding[p] if p.startswith("?") else p for p in params)
        except KeyError as exc:
            raise self._error(f"variable {exc.args[0]} is not bound") from None
        kind = pvar.fluent_type
        if kind == "non-fluent":
            value = self.nf_values[name].get(objs, pvar.default)
            if value is None:
                raise self.isrc.error(f"non-fluent {ground_name(name, objs)} has no value and no default", name)
            if pvar.range in self.objects:
                return self._enum_const(str(self._value(self.dsrc, name, pvar.range, value, "default")))
            return E.Const(value if isinstance(value, bool) else float(value))
        if kind == "interm-fluent":
            found = self.interm_index.get((name, objs))
            index = None if found is None else len(self.state_keys) + found
        else:
            index = (self.state_index if kind == "state-fluent" else self.action_index).get((name, objs))
        if index is None:
            raise self._error(f"{ground_name(name, objs)} has arguments of the wrong type")
        return E.Fluent("action" if kind == "action-fluent" else "state", index)

    def _bindings(self, op: str, typed: tuple[tuple[str, str], ...], body: Expression,
                  binding: dict[str, str]) -> Iterator[tuple[str, ...]]:
        """The objects to bind to the variables of ``typed``, in ``itertools.product`` order. For exists and sum,
        bindings under which a plain non-fluent conjunct of the body is false contribute nothing, so they are
        skipped by one vectorized lookup in the non-fluent tables instead of being grounded one by one."""
        domains = [self.objects[t] for _, t in typed]
        mask = self._guard_mask(typed, body, binding) if op in ("or", "+") else None
        if mask is None:
            return itertools.product(*domains)
        return (tuple(domains[q][i] for q, i in enumerate(row)) for row in np.argwhere(mask).tolist())

    def _guard_mask(self, typed: tuple[tuple[str, str], ...], body: Expression,
                    binding: dict[str, str]) -> np.ndarray | None:
        """Boolean array over the bindings of ``typed``: false where a conjunct of ``body`` that is a (negated)
        non-fluent is false. None when the body has no such conjunct (or one this fast path does not handle)."""
        decoded = self._decode(body)
        if decoded[0] == "junction" and decoded[1] == "and":
            candidates = [part for part, _ in self._split_junction(body, decoded[2])[0]]
        elif decoded[0] in ("pvar", "apply"):
            candidates = [body]
        else:
            return None
        shape = tuple(len(self.objects[t]) for _, t in typed)
        mask = None
        for part in candidates:
            found = self._guard_array(part, typed, shape, binding)
            if found is not None:
                mask = found if mask is None else mask & found
        return None if mask is None else np.broadcast_to(mask, shape)

    def _guard_array(self, part: Expression, typed: tuple[tuple[str, str], ...], shape: tuple[int, ...],
                     binding: dict[str, str]) -> np.ndarray | None:
        decoded = self._decode(part)
        negate = decoded[0] == "apply" and decoded[1] == "not"
        if negate:
            decoded = self._decode(decoded[2][0])
        if decoded[0] != "pvar":
            return None
        pvar = self.pvars.get(decoded[1])
        if pvar is None or pvar.fluent_type != "non-fluent" or len(decoded[2]) != pvar.arity or pvar.range != "bool":
            return None
        table = self._non_fluent_array(decoded[1])
        if table is None:
            return None
        axes = {v: (q, t) for q, (v, t) in enumerate(typed)}
        index = []
        for param, ptype in zip(decoded[2], pvar.param_types or [], strict=True):
            if param in axes:
                q, vtype = axes[param]
                if vtype != ptype:
                    return None
                index.append(np.arange(shape[q]).reshape([-1 if k == q else 1 for k in range(len(shape))]))
            else:
                obj = binding.get(param) if param.startswith("?") else param
                if obj is None or self.object_type.get(obj) != ptype:
                    return None
                index.append(np.full((1,) * len(shape), self.object_position[obj]))
        values = table[tuple(index)] if index else table.reshape((1,) * len(shape))
        return ~values if negate else values

    def _non_fluent_array(self, name: str) -> np.ndarray | None:
        """Truth values of non-fluent ``name`` over its parameter objects (None if some value is missing)."""
        if name not in self._nf_arrays:
            pvar = self.pvars[name]
            types = pvar.param_types or []
            shape = tuple(len(self.objects[t]) for t in types)
            values = self.nf_values[name]
            if pvar.default is None and len(values) < int(np.prod(shape, dtype=np.int64)):
                self._nf_arrays[name] = None
            else:
                table = np.full(shape, bool(pvar.default), dtype=bool)
                for objs, value in values.items():
                    table[tuple(self.object_position[o] for o in objs)] = bool(value)
                self._nf_arrays[name] = table
        return self._nf_arrays[name]

    def _ground_aggregate(self, node: Expression, decoded: tuple[Any, ...], binding: dict[str, str]) -> E.Expr:
        _, op, typed, body = decoded
        free = sorted(self._free_vars(node))
        try:
            key = (id(node), tuple(binding[v] for v in free))
        except KeyError as exc:
            raise self._error(f"variable {exc.args[0]} is not bound") from None
        found = self._memo.get(key)
        if found is not None:
            return found
        names = [v for v, _ in typed]
        inner = dict(binding)
        parts: list[E.Expr] = []
        result: E.Expr | None = None
        absorbing = op == "or"
        for objs in self._bindings(op, typed, body, binding):
            inner.update(zip(names, objs, strict=True))
            g = self._ground(body, inner)
            if op in ("and", "or") and isinstance(g, E.Const):
                if bool(g.value) == absorbing:
                    result = E.Const(absorbing)
                    break
                continue
            parts.append(g)
        if result is None:
            if op == "avg":
                count = max(1, len(list(itertools.product(*(self.objects[t] for _, t in typed)))))
                result = E.apply("*", [E.Const(1.0 / count), E.apply("+", parts)])
            elif op in ("min", "max"):
                if not parts:
                    raise self._error(f"{op} over an empty set of objects")
                result = E.apply(op, parts)
            else:
                result = E.apply(op, parts)
        self._memo[key] = result
        return result


def _chain(node: Expression, ops: tuple[str, ...]) -> list[tuple[Expression, bool]]:
    """The terms of the left-nested chain of binary ``ops`` rooted at ``node`` (``a - b + c`` is ``(a - b) + c``),
    in written order, each with whether it is subtracted; iterative. Right operands that are chains themselves stay
    one term (grouped as written, so constants are summed in the order they always were)."""
    terms: list[tuple[Expression, bool]] = []
    while True:
        group, op = node.etype
        args = node.args
        if group != "arithmetic" or op not in ops or len(args) != 2:
            terms.append((node, False))
            return terms[::-1]
        terms.append((args[1], op == "-"))
        node = args[0]


def _junction_parts(node: Expression, junction: str) -> list[Expression]:
    """The operands of a nest of conjunctions (``junction`` = ``and``) or disjunctions, flattened in written order;
    iterative."""
    parts: list[Expression] = []
    stack = [node]
    while stack:
        current = stack.pop()
        group, op = current.etype
        if group == "boolean" and _JUNCTIONS.get(op) == junction:
            stack.extend(reversed(current.args))
        else:
            parts.append(current)
    return parts


def _children(decoded: tuple[Any, ...]) -> tuple[Any, ...]:
    """The lifted sub-expressions a decoded node is grounded from (none for constants, fluents, object tests)."""
    kind = decoded[0]
    if kind in ("const", "pvar", "objcmp"):
        return ()
    if kind in ("apply", "junction"):
        return tuple(decoded[2])
    if kind == "sum":
        return tuple(part for part, _ in decoded[1])
    if kind == "aggregate":
        return (decoded[3],)
    if kind == "switch":
        return (decoded[1], *decoded[3], *((decoded[4],) if decoded[4] is not None else ()))
    if kind == "Discrete":
        return tuple(decoded[3])
    return tuple(decoded[1:])  # if (condition, then, else), Bernoulli, KronDelta
