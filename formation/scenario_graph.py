"""Cross-field checks of a scenario's formation graph (ids, leader, follows, cycles, links).

Read leniently from raw (not yet validated) or validated data, so that a graph problem is
reported beside the field errors of the same file. The chains issue moves these checks into a
pure `agents.formation_graph`; until then this module is their only owner.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterator, Mapping
from typing import Any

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

    Exactly one leader; unique ids; every follower's ``follows`` names another existing car; no
    cycles; a link joins a follower to the car it follows, at most once per pair.
    """
    cars, links = _graph_of(data)
    ids = [c[0] for c in cars]
    where: dict[str, int] = {}
    for i, (cid, _, _) in enumerate(cars):
        if cid is None:
            continue
        if cid in where:
            yield f"cars[{i}].id: duplicate id {cid!r} (also cars[{where[cid]}])"
        else:
            where[cid] = i
    known = ", ".join(c for c in ids if c is not None)
    leaders = [i for i, c in enumerate(cars) if c[1] == "leader"]
    if not leaders and cars:
        yield "cars: no car has role = \"leader\"; exactly one is needed"
    elif len(leaders) > 1:
        names = ", ".join(f"cars[{i}] ({cars[i][0]})" for i in leaders)
        yield f"cars: exactly one leader is allowed, found {len(leaders)}: {names}"
    graph_ok = True
    for i, (cid, role, follows) in enumerate(cars):
        if follows is None or role == "leader":
            continue
        if follows not in where:
            graph_ok = False
            close = difflib.get_close_matches(follows, list(where), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            yield f"cars[{i}] ({cid}).follows: no car has id {follows!r}{hint}; cars: {known}"
        elif follows == cid:
            graph_ok = False
            yield f"cars[{i}] ({cid}).follows: a car cannot follow itself"
    if graph_ok:
        reported: set[frozenset[str]] = set()
        for i, (cid, role, follows) in enumerate(cars):
            if cid is None or role == "leader":
                continue
            seen = [cid]
            cur = follows
            while cur is not None:
                if cur in seen:
                    cycle = seen[seen.index(cur):]
                    if frozenset(cycle) not in reported:
                        reported.add(frozenset(cycle))
                        chain = " -> ".join([*cycle, cur])
                        yield (f"cars[{i}] ({cid}).follows: cycle ({chain}, where '->' reads "
                               "'follows'); every chain must end at the leader")
                    break
                seen.append(cur)
                nxt = cars[where[cur]]
                cur = nxt[2] if nxt[1] != "leader" else None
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
