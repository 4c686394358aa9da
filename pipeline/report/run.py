"""A recorded run as tables: what the MCAP reader hands to the analysis.

One ``pandas.DataFrame`` per stream, one row per message, columns flattened from the
message fields: ``t_ns``, ``seq``, ``values.T_sh_out``, ``quality.T_sh_out``, ... (nested
dicts joined with ``.``; lists kept as Python lists). ``log_time_ns`` is the MCAP log time.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import pandas as pd


@dataclass(frozen=True)
class TopicSummary:
    """One MCAP channel as read."""

    topic: str  # channel topic (the Zenoh key expression, e.g. hrsg/u1/sample)
    stream: str  # stream name: key after hrsg/<unit>/ ("sample", "health/estimator")
    unit: str | None  # unit name from the key; None when the key is not hrsg/<unit>/...
    schema: str  # schema (message type) name; "" when the channel has none
    messages: int  # messages decoded into the table
    rejected: int  # messages that could not be decoded (counted, skipped)
    first_t_ns: int | None  # first log time, UTC ns
    last_t_ns: int | None  # last log time, UTC ns


@dataclass
class RunData:
    """A run read from its MCAP: tables of the chosen unit, topics, metadata, problems."""

    path: str  # where it was read from (for messages and the report)
    tables: dict[str, pd.DataFrame]  # stream name -> table (only streams that were read)
    topics: list[TopicSummary] = field(default_factory=list)  # every channel in the file
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # name -> record
    manifest: dict[str, Any] | None = None  # the audit manifest beside the file, if found
    warnings: list[str] = field(default_factory=list)  # what was wrong and skipped
    complete: bool = True  # the file was read to its footer without a problem
    sha256: str | None = None  # of the MCAP file's bytes
    unit: str | None = None  # the unit whose streams are in ``tables``

    def table(self, stream: str) -> pd.DataFrame | None:
        """The table of ``stream``, or None when absent or empty."""
        df = self.tables.get(stream)
        if df is None or len(df) == 0:
            return None
        return df

    @property
    def run_info(self) -> dict[str, str]:
        """The recorder's run metadata record: ``hrsg.run`` (or ``run``) with run id, command
        line, config, input file and its sha256; empty when the file has none."""
        return self.metadata.get("hrsg.run") or self.metadata.get("run") or {}
