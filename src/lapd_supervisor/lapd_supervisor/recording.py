"""The start interlock's view of the run's recorder (pure: the graph comes in as a function).

A run that starts before its recorder subscribes has a bag without its start: DDS does not
deliver to a reader what was published before it matched.  The supervisor node
(``recorder_node`` parameter) looks the recorder's subscriptions up in the ROS graph and
hands :func:`not_recorded`'s answer to
:meth:`lapd_supervisor.state_machine.Supervisor.set_recording`.
"""

from __future__ import annotations

from typing import Callable, Iterable, Sequence

from lapd_msgs_py import topics

#: What the recorder must subscribe to before a start: what the supervisor publishes, the
#: sensors it acts on and the proposals it commands (the bag of a run holds its start).
RECORDED_AT_START = (topics.SUPERVISOR_STATE_TOPIC, topics.LASER_ENABLE_TOPIC, topics.POWER_CMD_TOPIC,
                     topics.SPEED_CMD_TOPIC, topics.PYROMETER_TOPIC, topics.CCD_TOPIC, topics.STAGE_TOPIC,
                     topics.ANCILLARY_PROPOSAL_TOPIC)


def not_recorded(recorder_node: str, subscribers_of: Callable[[str], Sequence[str]],
                 matched_of: Callable[[str], int | None] = lambda topic: None,
                 recorded: Iterable[str] = RECORDED_AT_START) -> str:
    """What of ``recorded`` the recorder does not yet get, in words: the first topic that
    ``recorder_node`` does not subscribe to, or one of our own whose writer has not yet matched
    every subscription the graph shows ('' when neither, or when ``recorder_node`` is '').

    ``subscribers_of(topic)`` gives the node names of a topic's subscriptions (the graph);
    ``matched_of(topic)`` the number of subscriptions our own writer of it has matched, None
    for a topic we do not publish.  A subscription shows in the graph before the writer has
    matched it (a latched state published in between
    reached a reader only as the state after it), and only a matched reader gets every sample from then on.
    """
    if not recorder_node:
        return ""
    for topic in recorded:
        subscribers = subscribers_of(topic)
        if recorder_node not in subscribers:
            return f"the recorder {recorder_node} does not subscribe to {topic} yet"
        matched = matched_of(topic)
        if matched is not None and matched < len(subscribers):
            # (a subscription with a QoS incompatible with ours never matches: docs/interfaces.md, QoS)
            return (f"our writer of {topic} has matched {matched} of its {len(subscribers)} subscriptions "
                    f"({recorder_node}'s among them)")
    return ""
