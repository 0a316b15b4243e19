"""Campaigns: many closed-loop flights (scenarios x agent counts x seeds x settings) flown in
parallel on local worker processes or a Dask cluster, into a Parquet table and a report.

- :mod:`~codegen.experiments.campaign.matrix`: parse the options and expand the flight matrix
  (validation only, nothing written);
- :mod:`~codegen.experiments.campaign.flight`: one flight -> one table row (runs in the workers);
- :mod:`~codegen.experiments.campaign.executor`: local processes and Dask behind one interface;
- :mod:`~codegen.experiments.campaign.results`: the Parquet dataset, resume keys, kept logs;
- :mod:`~codegen.experiments.campaign.run`: builds, scheduling, progress;
- :mod:`~codegen.experiments.campaign.report`: ``report.md`` and its figures from the table alone.
"""

from __future__ import annotations

__all__: list[str] = []
