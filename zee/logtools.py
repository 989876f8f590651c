"""``python -m zee.logtools record|replay|log ...``: the log commands by their old path.

The log tools live in :mod:`zee.log`; the names this module held before are re-exported for their importers.
"""

from __future__ import annotations

import sys

from zee.log.cli import (
    add_commands,
    cmd_export,
    cmd_info,
    cmd_plot,
    cmd_replay,
    format_goal_replay,
    format_setpoint_replay,
    main,
)
from zee.log.dummy import GoalReplay, replay_against_dummy, replay_goals_against_dummy
from zee.log.dummy_setpoints import DummyComparison, DummyReplay, replay_setpoints_against_dummy
from zee.log.export import ExportStats, export_json
from zee.log.files import LogError, log_files
from zee.log.goals import (
    DEFAULT_TOLERANCE,
    GoalComparison,
    RecordedGoal,
    compare_goals,
    recorded_goals,
    recorded_setpoints,
)
from zee.log.info import ChannelInfo, GoalsInfo, LogInfo, format_info, log_info
from zee.log.plot import plot_hand
from zee.log.reader import FileReport, LogMessage, decode, iter_log
from zee.log.replay import REPLAY_PREFIX, ReplayStats, live_hands, recorded_hands, replay

__all__ = [
    "DEFAULT_TOLERANCE",
    "REPLAY_PREFIX",
    "ChannelInfo",
    "DummyComparison",
    "DummyReplay",
    "ExportStats",
    "FileReport",
    "GoalComparison",
    "GoalReplay",
    "GoalsInfo",
    "LogError",
    "LogInfo",
    "LogMessage",
    "RecordedGoal",
    "ReplayStats",
    "add_commands",
    "cmd_export",
    "cmd_info",
    "cmd_plot",
    "cmd_replay",
    "compare_goals",
    "decode",
    "export_json",
    "format_goal_replay",
    "format_info",
    "format_setpoint_replay",
    "iter_log",
    "live_hands",
    "log_files",
    "log_info",
    "plot_hand",
    "recorded_goals",
    "recorded_hands",
    "recorded_setpoints",
    "replay",
    "replay_against_dummy",
    "replay_goals_against_dummy",
    "replay_setpoints_against_dummy",
]

if __name__ == "__main__":
    sys.exit(main())
