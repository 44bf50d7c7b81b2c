"""The field check right after a run, as a library (``pipeodo check`` is :mod:`pipeodo.app.commands.check`).

    from pipeodo.app.check.engine import run_check
    from pipeodo.app.check.options import CheckOptions
    result = run_check(LOG, REPORT, CheckOptions(ground_truth=True))   # a CheckResult; REPORT/ written

Modules, one job each: ``options`` (CheckOptions), ``result`` (the result dataclasses and their
summary.json form), ``engine`` (run_check: the stages in order), ``health`` (sensor verdicts),
``trajectory`` (estimate, file or ground truth), ``log_pass`` (rings, colours, watchers, coarse to
fine), ``watch`` (encoder distance, IMU saturation), ``rings`` (laser ring and colours of a frame),
``anchoring`` (elbows bridged, the map on the pipe axis), ``analysis`` (findings and exports),
``report`` (report.html), ``thresholds`` (every threshold once), ``progress`` (the progress protocol).

This file imports nothing, so that the CLI can read the options without loading numpy.
"""
