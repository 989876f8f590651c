"""Who may do what on the bus: the roles of zee's access control, as a Zenoh ``access_control`` block.

One definition serves both deployments: ``deploy/router-acl.json5`` (a hardened router, tested to hold
exactly :func:`access_control` for its hands) and the embedded mesh, whose seed `zee up` runs as a Zenoh
router enforcing it on every session (:class:`zee.stack.Stack`). Each Zenoh user is one role:

* ``commander``   put set-points, goal requests, feedback and results; serve grasp/cancel/list and results
* ``extractor``   put and serve hand models and catalogs; serve define/undefine/describe
* ``hal-<hand>``  put only ``<hand>/state``, serve only ``<hand>/hal/info`` and ``<hand>/sim/*``
* ``operator``    query the RPCs (send goals) and the recorder's controls; no puts at all
* ``recorder``    read everything, serve ``@recorder/*``

Every role reads everything (subscribe, presence, models, catalogs, results). Puts are allowed on these
keys only, so nobody fills the recorder's disk with made-up keys. The embedded mesh adds ``hal`` (a HAL of
any hand, for hands its seed was not told about; what ``zee hal-dummy`` and the other HALs present when
started by hand) and ``zee``, the installation's owner, allowed everything: tools such as ``zee replay``
and ``zee view`` present it.

Rules match a key expression when the rule's expression includes it; ``**`` never matches a chunk
starting with ``@``, so the ``@adv`` keys of latched publishers (zenoh-ext) and ``@recorder`` are listed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from zee.keys import CATALOG, GOAL, HAL_INFO, MODEL, RPC, SETPOINT, SIM, HandKeys, KeySpace

__all__ = [
    "COMMANDER",
    "EXTRACTOR",
    "HAL",
    "OPERATOR",
    "OWNER",
    "RECORDER",
    "ROLES",
    "access_control",
    "hal_user",
    "role_of",
]

OWNER = "zee"
OPERATOR = "operator"
COMMANDER = "commander"
EXTRACTOR = "extractor"
RECORDER = "recorder"
HAL = "hal"
ROLES = (OWNER, OPERATOR, COMMANDER, EXTRACTOR, RECORDER, HAL)  # the users every installation has

_ALL_MESSAGES = ["put", "delete", "declare_subscriber", "declare_queryable", "query", "reply",
                 "liveliness_token", "declare_liveliness_subscriber", "liveliness_query"]


def role_of(module: str) -> str:
    """The user a service module presents when nothing says otherwise (a HAL of any hand for a HAL)."""
    if module.startswith("services.hal_") and module.endswith(".service"):
        return HAL
    return {"services.extractor.service": EXTRACTOR, "services.commander.service": COMMANDER,
            "zee.recorder": RECORDER}.get(module, OWNER)


def hal_user(hand: str) -> str:
    """The user of the HAL of ``hand``; ``hal`` for a hand id that cannot be one (``:`` ends a user name)."""
    return HAL if ":" in hand else f"hal-{hand}"


def _rule(rule_id: str, messages: Sequence[str], keys: Sequence[str], flow: str = "ingress") -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": list(messages),
            "key_exprs": list(keys)}


def _hal_rules(name: str, hand: HandKeys) -> list[dict[str, Any]]:
    """The writes of the HAL of one hand (or of any hand: base ``zee/*``)."""
    return [_rule(f"{name}-state", ["put"], [hand.state]),
            _rule(f"{name}-info", ["declare_queryable"], [hand.hal_info, f"{hand.base}/{SIM}/*"]),
            _rule(f"{name}-alive", ["liveliness_token"], [hand.alive("hal")])]


def access_control(hands: Sequence[str], *, root: str = "zee", owner: str | None = None,
                   any_hal: str | None = None) -> dict[str, Any]:
    """The ``access_control`` config: default deny, one subject per role, a HAL subject per hand.

    ``root`` is the key space's base (``zee``, or ``<prefix>/zee``); ``owner`` names a user allowed
    everything and ``any_hal`` one allowed to be the HAL of any hand (both: the embedded mesh).
    """
    space = KeySpace.from_base(root)
    each = space.all_hands
    adv = f"{space.base}/**/@adv/**"  # zenoh-ext's latched publishers' plumbing, at any depth
    everything = [space.all, adv, space.recorder_any]
    rules = [
        # What the router sends to any session: sending is harmless, injecting is decided below.
        _rule("observe", _ALL_MESSAGES, everything, "egress"),
        # Subscribing, presence, fetching, and zenoh-ext's latched publishers' plumbing.
        _rule("read", ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query", "reply"],
              everything),
        _rule("read-queries", ["query"], [each(MODEL), each(CATALOG), each(HAL_INFO), space.all_goal_results, adv,
                                          space.recorder("status")]),
        _rule("adv-plumbing", ["liveliness_token"], [adv]),
        _rule("operate", ["query"], [each(f"{RPC}/**"), each(f"{SIM}/*"), space.recorder_any]),
        _rule("command", ["put"], [each(SETPOINT), *(each(f"{GOAL}/*/{what}") for what in ("request", "feedback",
                                                                                          "result"))]),
        _rule("command-serve", ["declare_queryable"], [*(space.all_rpc(n) for n in ("grasp", "cancel", "list")),
                                                       space.all_goal_results]),
        _rule("command-alive", ["liveliness_token"], [space.all_alive("commander")]),
        _rule("extract", ["put", "declare_queryable"], [each(MODEL), each(CATALOG), each(f"{MODEL}/@adv/**"),
                                                        each(f"{CATALOG}/@adv/**")]),
        _rule("extract-serve", ["declare_queryable"], [space.all_rpc(n) for n in ("define", "undefine", "describe")]),
        _rule("extract-alive", ["liveliness_token"], [space.all_alive("extractor")]),
        _rule("record-serve", ["declare_queryable"], [space.recorder_any]),
    ]
    shared = ["observe", "read", "read-queries", "adv-plumbing"]
    roles: list[tuple[str, list[str]]] = [
        (COMMANDER, [*shared, "command", "command-serve", "command-alive"]),
        (EXTRACTOR, [*shared, "extract", "extract-serve", "extract-alive"]),
        (RECORDER, [*shared, "record-serve"]),
        (OPERATOR, [*shared, "operate"]),
    ]
    # The hand id is part of every key, so no HAL can pose as another hand.
    for hand in dict.fromkeys(h for h in hands if hal_user(h) != HAL):
        user = hal_user(hand)
        rules += _hal_rules(user, space.hand(hand))
        roles.append((user, [*shared, f"{user}-state", f"{user}-info", f"{user}-alive"]))
    if any_hal is not None:
        rules += _hal_rules(any_hal, HandKeys(f"{space.base}/*", "*"))
        roles.append((any_hal, [*shared, f"{any_hal}-state", f"{any_hal}-info", f"{any_hal}-alive"]))
    if owner is not None:
        anything = ["**", "**/@adv/**", "**/@recorder/**"]  # also outside the key space: replays, tools
        rules += [_rule("own", _ALL_MESSAGES, anything), _rule("own-observe", _ALL_MESSAGES, anything, "egress")]
        roles.append((owner, ["own", "own-observe"]))
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        # A session matches the first subject its user is listed in: each user is in one subject.
        "subjects": [{"id": user, "usernames": [user]} for user, _ in roles],
        "policies": [{"id": user, "subjects": [user], "rules": names} for user, names in roles],
    }
