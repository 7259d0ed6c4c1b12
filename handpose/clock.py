"""The one timestamp format of every record the project writes: bundle manifests (`created`),
the job store (`created`, `updated`, events), the bundle registry's index (`added`) and the
layout alarm (`since`, `reset_at`). RFC 3339 in UTC with milliseconds and a `Z`, so records
sort as text in time order. Standard library only: the job store (jobstore/, no numpy)
imports it as the bundle code does.
"""

from __future__ import annotations

from datetime import UTC, datetime


def utc_now() -> str:
    """The current time, RFC 3339 UTC to the millisecond: '2026-12-16T21:05:00.123Z'."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
