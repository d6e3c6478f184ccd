"""Cross-field checks of a scenario's formation graph (ids, leader, follows, cycles, links).

Read leniently from raw (not yet validated) or validated data, so that a graph problem is
reported beside the field errors of the same file. The cars' graph rules are
`agents.formation_graph` (their one owner); the link rules are here.
"""

from __future__ import annotations

from collections.abc import Iterator, Mapping
from typing import Any

from agents.formation_graph import Node, graph_problems
from bus.keys import RESERVED_IDS

_CarNode = tuple[str | None, str | None, str | None]  # (id, role, follows); None if not a str


def _graph_of(data: Any) -> tuple[list[_CarNode], list[tuple[str | None, str | None]]]:
    """The formation graph read leniently from raw or validated data (non-strings -> None)."""
    def text(x: Any) -> str | None:
        return x if isinstance(x, str) else None

    def get(obj: Any, key: str) -> Any:
        if isinstance(obj, Mapping):
            return obj.get(key)
        return getattr(obj, key if key != "from" else "from_", None)

    cars_raw = get(data, "cars")
    links_raw = get(data, "links")
    cars = [(text(get(c, "id")), text(get(c, "role")), text(get(c, "follows")))
            for c in (cars_raw if isinstance(cars_raw, list) else [])]
    links = [(text(get(lk, "from")), text(get(lk, "to")))
             for lk in (links_raw if isinstance(links_raw, list) else [])]
    return cars, links


def formation_problems(data: Any) -> Iterator[str]:
    """Cross-field checks of the formation graph, each ``path: message``.

    The cars' graph (``agents.formation_graph.graph_problems``: exactly one leader; unique ids;
    every follower's ``follows`` names another existing car; no cycles); a link joins a follower
    to the car it follows, at most once per pair.
    """
    cars, links = _graph_of(data)
    yield from graph_problems([Node(*c) for c in cars], check_roles=False)
    ids = [c[0] for c in cars]
    for i, cid in enumerate(ids):
        if cid in RESERVED_IDS:
            yield (f"cars[{i}].id: {cid!r} is reserved for the run's own processes; reserved: "
                   f"{', '.join(RESERVED_IDS)}")
    where: dict[str, int] = {}
    for i, cid in enumerate(ids):
        if cid is not None and cid not in where:
            where[cid] = i
    known = ", ".join(c for c in ids if c is not None)
    by_pair: dict[tuple[str, str], int] = {}
    for j, (src, dst) in enumerate(links):
        if dst is None or src is None:
            continue  # a type error, reported by the field validation
        if dst not in where:
            yield f"links[{j}].to: no car has id {dst!r}; cars: {known}"
            continue
        if src not in where:
            yield f"links[{j}].from: no car has id {src!r}; cars: {known}"
            continue
        d_role, d_follows = cars[where[dst]][1], cars[where[dst]][2]
        if d_role == "leader" or d_follows != src:
            want = f"{dst} follows {d_follows!r}" if d_role != "leader" else f"{dst} is the leader"
            yield (f"links[{j}]: a link joins a follower to the car it follows ({src} -> {dst} "
                   f"given, but {want})")
            continue
        if (src, dst) in by_pair:
            yield f"links[{j}]: duplicate link {src} -> {dst} (also links[{by_pair[(src, dst)]}])"
        by_pair[(src, dst)] = j
