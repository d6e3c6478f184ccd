"""The formation graph, one owner: who follows whom, chain order, depth, validation, offset rule.

A formation is a tree rooted at exactly one leader: every car has a unique id; the leader
follows no car; every follower follows another existing car; following ``follows`` from any
car ends at the leader (no cycle). The depth k of a car is the number of links from the leader
(leader 0); the chain order lists the cars by (depth, position in the input), so every car
comes after the car it follows. Initial states not given explicitly come from the design
notes' offset rule (``agents.plant.offset_rule_initial``) applied to the predecessor's resolved
initial state, with the car's depth as k.

Used by the scenario validator (``formation/scenario/document.py``: its messages are
:func:`graph_problems`), the harness (``agents/harness.py``), the metrics
(``formation/analysis/metrics.py``) and, through the resolved scenario, every car process.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from agents.config import InitialState
from agents.plant import offset_rule_initial

ROLES = ("leader", "follower")


@dataclass(frozen=True, slots=True)
class Node:
    """One car of the graph: id, role, the id it follows (None for the leader)."""

    car_id: str | None
    role: str | None
    follows: str | None


class FormationError(ValueError):
    """An invalid formation graph; ``problems`` lists every problem, one line each."""

    def __init__(self, problems: Sequence[str]) -> None:
        self.problems = list(problems)
        super().__init__(
            "invalid formation (a tree under exactly one leader is needed): "
            + "; ".join(self.problems)
        )


def _text(x: Any) -> str | None:
    return x if isinstance(x, str) else None


def node_of(car: Any) -> Node:
    """A :class:`Node` of a car given as a mapping or an object with ``car_id``/``id``, ``role``
    and ``follows`` (non-strings read as None)."""
    if isinstance(car, Node):
        return car
    if isinstance(car, Mapping):
        cid = car.get("car_id", car.get("id"))
        return Node(_text(cid), _text(car.get("role")), _text(car.get("follows")))
    cid = getattr(car, "car_id", None)
    if cid is None:
        cid = getattr(car, "id", None)
    return Node(_text(cid), _text(getattr(car, "role", None)), _text(getattr(car, "follows", None)))


def graph_problems(cars: Iterable[Any], check_roles: bool = True) -> Iterator[str]:
    """Every problem of the graph, each ``cars[i] (id).field: message`` (empty if valid).

    Exactly one leader; unique ids; every follower's ``follows`` names another existing car; no
    cycles. With ``check_roles`` also: a role is "leader" or "follower", a leader follows no car,
    a follower names the car it follows (the scenario validator checks these per field itself
    and passes False).
    """
    nodes = [node_of(c) for c in cars]
    ids = [n.car_id for n in nodes]
    where: dict[str, int] = {}
    for i, n in enumerate(nodes):
        if n.car_id is None:
            continue
        if n.car_id in where:
            yield f"cars[{i}].id: duplicate id {n.car_id!r} (also cars[{where[n.car_id]}])"
        else:
            where[n.car_id] = i
    known = ", ".join(c for c in ids if c is not None)
    leaders = [i for i, n in enumerate(nodes) if n.role == "leader"]
    if not leaders and nodes:
        yield "cars: no car has role = \"leader\"; exactly one is needed"
    elif len(leaders) > 1:
        names = ", ".join(f"cars[{i}] ({nodes[i].car_id})" for i in leaders)
        yield f"cars: exactly one leader is allowed, found {len(leaders)}: {names}"
    graph_ok = True
    for i, n in enumerate(nodes):
        if not check_roles:
            break
        if n.role not in ROLES:
            graph_ok = False
            yield f"cars[{i}] ({n.car_id}).role: must be 'leader' or 'follower', got {n.role!r}"
        elif n.role == "leader" and n.follows is not None:
            graph_ok = False
            yield f"cars[{i}] ({n.car_id}).follows: a leader follows no car"
        elif n.role == "follower" and n.follows is None:
            graph_ok = False
            yield f"cars[{i}] ({n.car_id}).follows: a follower must name the car it follows"
    for i, n in enumerate(nodes):
        if n.follows is None or n.role == "leader":
            continue
        if n.follows not in where:
            graph_ok = False
            close = difflib.get_close_matches(n.follows, list(where), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            yield (f"cars[{i}] ({n.car_id}).follows: no car has id {n.follows!r}{hint}; "
                   f"cars: {known}")
        elif n.follows == n.car_id:
            graph_ok = False
            yield f"cars[{i}] ({n.car_id}).follows: a car cannot follow itself"
    if not graph_ok:
        return
    reported: set[frozenset[str]] = set()
    for i, n in enumerate(nodes):
        if n.car_id is None or n.role == "leader":
            continue
        seen = [n.car_id]
        cur = n.follows
        while cur is not None:
            if cur in seen:
                cycle = seen[seen.index(cur):]
                if frozenset(cycle) not in reported:
                    reported.add(frozenset(cycle))
                    chain = " -> ".join([*cycle, cur])
                    yield (f"cars[{i}] ({n.car_id}).follows: cycle ({chain}, where '->' reads "
                           "'follows'); every chain must end at the leader")
                break
            seen.append(cur)
            nxt = nodes[where[cur]]
            cur = nxt.follows if nxt.role != "leader" else None


@dataclass(frozen=True, slots=True)
class FormationGraph:
    """A valid formation graph (build with :meth:`of`).

    Attributes
    ----------
    ids : tuple[str, ...]
        Car ids in input order.
    leader : str
    follows : dict[str, str | None]
    depth : dict[str, int]
        k per car (leader 0).
    order : tuple[str, ...]
        Chain order: by (depth, input position).
    """

    ids: tuple[str, ...]
    leader: str
    follows: dict[str, str | None]
    depth: dict[str, int]
    order: tuple[str, ...]

    @classmethod
    def of(cls, cars: Iterable[Any]) -> FormationGraph:
        """Validate and build; raises :class:`FormationError` listing every problem."""
        nodes = [node_of(c) for c in cars]
        problems = list(graph_problems(nodes))
        if problems:
            raise FormationError(problems)
        ids = tuple(str(n.car_id) for n in nodes)
        follows = {str(n.car_id): (n.follows if n.role == "follower" else None) for n in nodes}
        leader = next(str(n.car_id) for n in nodes if n.role == "leader")
        depth: dict[str, int] = {}
        for cid in ids:
            path = []
            cur: str | None = cid
            while cur is not None and cur not in depth:
                path.append(cur)
                cur = follows[cur]
            k = -1 if cur is None else depth[cur]
            for p in reversed(path):
                k += 1
                depth[p] = k
        index = {cid: i for i, cid in enumerate(ids)}
        order = tuple(sorted(ids, key=lambda c: (depth[c], index[c])))
        return cls(ids=ids, leader=leader, follows=follows, depth=depth, order=order)

    def role(self, car_id: str) -> str:
        """"leader" or "follower"."""
        return "leader" if car_id == self.leader else "follower"

    def followers_of(self, car_id: str) -> tuple[str, ...]:
        """The cars that follow ``car_id`` directly, in chain order."""
        return tuple(c for c in self.order if self.follows[c] == car_id)

    def path_from_leader(self, car_id: str) -> tuple[str, ...]:
        """The followers from depth 1 down to ``car_id`` (empty for the leader)."""
        out: list[str] = []
        cur: str | None = car_id
        while cur is not None and cur != self.leader:
            out.append(cur)
            cur = self.follows[cur]
        return tuple(reversed(out))

    def cumulative(self, per_car: Mapping[str, float]) -> dict[str, float]:
        """Per car, the sum of ``per_car`` over :meth:`path_from_leader` (0 for the leader);
        with the delays T_k this is D_k, the delay from the leader along the chain, s."""
        return {c: float(sum(per_car[j] for j in self.path_from_leader(c))) for c in self.ids}

    def resolve_initials(
        self, initial: Mapping[str, InitialState | None], delay_s: Mapping[str, float]
    ) -> dict[str, InitialState]:
        """Every car's initial state: the given one, else the offset rule from the predecessor's
        resolved state with k = depth (ValueError if the leader has none)."""
        out: dict[str, InitialState] = {}
        for cid in self.order:
            given = initial.get(cid)
            if given is not None:
                out[cid] = given
                continue
            pred = self.follows[cid]
            if pred is None:
                raise ValueError(f"leader {cid!r} needs an initial state")
            out[cid] = offset_rule_initial(out[pred], float(delay_s[cid]), self.depth[cid])
        return {cid: out[cid] for cid in self.ids}
