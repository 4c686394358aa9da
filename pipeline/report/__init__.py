"""Post-event analysis of a recorded run: KPIs per stream, comparison, the HTML report.

The shell (``services/runlog.py``) reads an MCAP into a :class:`~pipeline.report.run.RunData`
(one table per stream); :func:`~pipeline.report.analysis.analyze` turns it into an
:class:`~pipeline.report.analysis.Analysis` (KPIs and aligned series);
:func:`~pipeline.report.html.render_report` renders one or more analyses as a
self-contained HTML page. Nothing here reads files or the clock.
"""
