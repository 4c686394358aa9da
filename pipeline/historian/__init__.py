"""Historian reader: tag maps, long/wide CSV and Parquet exports, units, time zones,
resampling onto the tick grid, and complete row accounting (DESIGN section 6).

```python
tagmap = load_tagmap(path) | parse_tagmap(text, path=...) | default_tagmap_for(file)
tagmap = tagmap_for(file, tags=None)   # FILE checked first ("no such file"), then the map
reader = open_historian(path, tagmap, required=(...))
for batch in reader.iter_batches(max_ticks=4096): ...   # TickBatch
reader.accounting                                       # complete after iteration
inspect_file(path, tagmap) -> Accounting;  accounting_to_json(acc) -> dict
```
"""

from pipeline.historian.reader import (
    HistorianReader,
    Progress,
    accounting_to_json,
    inspect_file,
    iso_utc,
    open_historian,
)
from pipeline.historian.tagmap import (
    default_tagmap_for,
    default_tagmap_path,
    load_tagmap,
    parse_tagmap,
    tagmap_for,
)
from pipeline.historian.types import (
    Q_BAD,
    Q_GOOD,
    Q_QUESTIONABLE,
    Q_STALE,
    Q_SUBSTITUTED,
    Accounting,
    RawBatch,
    SignalCounts,
    SignalMap,
    SourceOptions,
    TagMap,
    TickBatch,
)

__all__ = [
    "Q_BAD",
    "Q_GOOD",
    "Q_QUESTIONABLE",
    "Q_STALE",
    "Q_SUBSTITUTED",
    "Accounting",
    "HistorianReader",
    "Progress",
    "RawBatch",
    "SignalCounts",
    "SignalMap",
    "SourceOptions",
    "TagMap",
    "TickBatch",
    "accounting_to_json",
    "default_tagmap_for",
    "default_tagmap_path",
    "inspect_file",
    "iso_utc",
    "load_tagmap",
    "open_historian",
    "parse_tagmap",
    "tagmap_for",
]
