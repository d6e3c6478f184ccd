"""The secure profile's access control: who may put, subscribe and declare what, by certificate.

`access_control` builds the Zenoh ``access_control`` block a router enforces. The default is
*deny*; each identity is a subject matched by its certificate's common name
(``cert_common_names``) and gets exactly what its role needs, derived from the key names of
`bus.keys` (the single owner of key names) and from the follow graph:

=========  =========================================================================================
car C      put its own ``pose``, ``horizon`` (virtual clock), ``status``, ``telemetry``; declare
           its own liveliness token ``alive/C``; subscribe to the pose and horizon of the car it
           follows, to ``control`` and to its own ``receipt``; watch liveliness (a supervised car
           notices its launcher vanish)
recorder   subscribe to every car's ``telemetry`` and ``status``; put on ``control`` (it conducts
           the start: the epoch; a hand-started run has no launcher) and on every car's
           ``receipt``; its own token; watch liveliness (which cars are alive)
launcher   put on ``control`` (stop); subscribe to ``status`` (progress); its own token
=========  =========================================================================================

A rule names the flow as Zenoh sees it at the router: *ingress* is what a client sends to the
router (its puts, its subscriptions, its tokens), *egress* what the router sends to that client
(the samples it subscribed to, other subscriptions matching its publishers, the tokens it
watches). So a car holding F1's certificate that puts on L's pose key is dropped at the router's
ingress, and nothing another car could do reaches a follower except its predecessor's pose.
The rules hold for every run id (``formation/*/...``): certificates, not run ids, separate
identities.

Known limits (Zenoh's, stated): access control is enforced only by the node that holds it, so a
process that links directly to another as a peer bypasses it, and multicast scouting and
multicast transports are never filtered. The secure profile therefore runs every process as a
client of the router with multicast scouting off (`bus.config.BusSettings` refuses a secure peer).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from bus.keys import LAUNCHER_ID, RECORDER_ID, AnyRunKeys

WATCH = ["declare_liveliness_subscriber", "liveliness_query"]
"""Messages of a liveliness watcher (subscriber with history)."""


def _rule(rid: str, flows: list[str], messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {"id": rid, "permission": "allow", "flows": flows, "messages": messages,
            "key_exprs": sorted(set(keys))}


def _publisher(rid: str, keys: list[str], patterns: Sequence[str] = ()) -> list[dict[str, Any]]:
    """Put on `keys`, and learn of the subscribers matching them, whose key expressions may be
    the wildcard `patterns` (a client that hears of no subscriber does not send at all)."""
    return [_rule(f"{rid}-put", ["ingress"], ["put"], keys),
            _rule(f"{rid}-matching", ["egress"], ["declare_subscriber"], [*keys, *patterns])]


def _subscriber(rid: str, keys: list[str]) -> list[dict[str, Any]]:
    """Subscribe to `keys` and receive their samples."""
    return [_rule(f"{rid}-subscribe", ["ingress"], ["declare_subscriber"], keys),
            _rule(f"{rid}-receive", ["egress"], ["put"], keys)]


def _token(rid: str, key: str) -> list[dict[str, Any]]:
    return [_rule(f"{rid}-token", ["ingress"], ["liveliness_token"], [key])]


def _watcher(rid: str, pattern: str) -> list[dict[str, Any]]:
    return [_rule(f"{rid}-watch", ["ingress"], WATCH, [pattern]),
            _rule(f"{rid}-tokens", ["egress"], ["liveliness_token"], [pattern])]


def access_control(
    follows: Mapping[str, str | None],
    *,
    recorder: str = "recorder",
    launcher: str = "launcher",
    recorder_token: str = RECORDER_ID,
    launcher_token: str = LAUNCHER_ID,
    prefix: str = "formation",
) -> dict[str, Any]:
    """The router's ``access_control`` block for a run's follow graph.

    Parameters
    ----------
    follows : car id -> the car it follows (None for a leader); each car id is a certificate CN.
    recorder, launcher : the CNs of the recorder and the launcher.
    recorder_token, launcher_token : the liveliness ids they declare (`RunKeys.liveliness`).
    prefix : the key-space prefix (`bus.keys.RunKeys.prefix`).

    Raises
    ------
    ValueError
        If a car follows a car that is not in `follows`, or a CN is used twice.
    """
    k = AnyRunKeys(prefix=prefix)
    names = [*follows, recorder, launcher]
    if len(set(names)) != len(names):
        raise ValueError(f"access control: every identity needs its own name, got {names}")
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []

    def add(subject: str, cn: str, own: list[dict[str, Any]]) -> None:
        rules.extend(own)
        subjects.append({"id": subject, "cert_common_names": [cn]})
        policies.append({"id": f"policy-{subject}", "subjects": [subject],
                         "rules": [r["id"] for r in own]})

    for car, pred in follows.items():
        if pred is not None and pred not in follows:
            raise ValueError(f"access control: car {car!r} follows {pred!r}, which is not a car")
        rid = f"car-{car}"
        listen = [k.control(), k.receipt(car)] + (
            [k.pose(pred), k.horizon(pred)] if pred is not None else [])
        add(rid, car, [
            *_publisher(rid, [k.pose(car), k.horizon(car), k.status(car), k.telemetry(car)],
                        [k.status_all(), k.telemetry_all()]),
            *_token(rid, k.liveliness(car)),
            *_subscriber(rid, listen),
            *_watcher(rid, k.liveliness_all()),
        ])
    add("recorder", recorder, [
        *_subscriber("recorder", [k.telemetry_all(), k.status_all()]),
        *_publisher("recorder", [k.control(), k.receipt_all()]),
        *_token("recorder", k.liveliness(recorder_token)),
        *_watcher("recorder", k.liveliness_all()),
    ])
    add("launcher", launcher, [
        *_publisher("launcher", [k.control()]),
        *_subscriber("launcher", [k.status_all()]),
        *_token("launcher", k.liveliness(launcher_token)),
    ])
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}
