"""Readings of the paper's text, by name: where the nodes' springs pull and which torque the
reward charges (docs/design-choices.md, "Readings").

==============  ====================  =============================================
reading         node_reference        torque_term (eq. 9)
==============  ====================  =============================================
literal         shared (every node    total: tau of eq. 4 (gravity torque included)
                to p_tar, eq. 1)
literal-task    shared                task: tau_task of eq. 3 only
posture         posture (links 4, 6   total
                to their start
                positions)
posture-task    posture               task
ik              ik (links 4, 6 to an  total
                IK solution at p_tar)
ik-task         ik                    task
==============  ====================  =============================================

A reading is a pair of :class:`~avmc.envs.reach.EnvConfig` settings; ``--reading NAME`` sets
both, and the study reports the paper's mechanism claims under every reading.
"""

from __future__ import annotations

from avmc.errors import InputError

__all__ = ["DEFAULT_READING", "READINGS", "reading_of", "reading_settings"]

READINGS: dict[str, dict[str, str]] = {
    "literal": {"node_reference": "shared", "torque_term": "total"},
    "literal-task": {"node_reference": "shared", "torque_term": "task"},
    "posture": {"node_reference": "posture", "torque_term": "total"},
    "posture-task": {"node_reference": "posture", "torque_term": "task"},
    "ik": {"node_reference": "ik", "torque_term": "total"},
    "ik-task": {"node_reference": "ik", "torque_term": "task"},
}
DEFAULT_READING = "posture-task"


def reading_settings(name: str) -> dict[str, str]:
    """The env settings of a reading; InputError naming the readings there are."""
    try:
        return dict(READINGS[name])
    except KeyError:
        raise InputError(f"unknown reading {name!r}; allowed: {', '.join(READINGS)}") from None


def reading_of(node_reference: str, torque_term: str) -> str:
    """The name of the reading a (node_reference, torque_term) pair is."""
    pair = {"node_reference": node_reference, "torque_term": torque_term}
    return next(name for name, settings in READINGS.items() if settings == pair)
