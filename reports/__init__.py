"""Reports: results store -> figures, tables and a report with the paper's claims checked.

``fffb report RESULTS_DIR [--out DIR]`` calls :func:`cli_main`; :func:`build` does the work and
writes ``report.md``, a self-contained ``report.html`` (figures embedded), ``figures/*.png`` and
``tables/*.csv``. Reports read the results store (``protocols.store.load``) and never run an
agent. ``RESULTS_DIR`` is a protocol directory (holding ``protocol.json``), a root holding several
(one report section each), or a directory of runs without ``protocol.json`` (no claims).

Modules: ``data`` (the store as a Section: runs with their success split), ``metrics`` (pure
functions over curve matrices ``(num_runs, num_episodes)``), ``_rliable`` (IQM, intervals and
probability of improvement, reproducibly), ``tables``, ``claims``, ``figures``, ``render``,
``build``.

Which runs count: only finished runs (``done``) enter the split, tables, figures and claims;
incomplete and failed runs are counted and listed. A done run is a *success* when the task's
success rule (``tasks.get(task).success`` with the protocol's ``[success]`` overrides) holds on
its training scores, else *unsuccessful* (the paper's "Failure (5)").

Claim metrics (the ``metric`` of an ``[[expect]]`` block). A claim selects runs by ``task``
(default: the only task) and ``method`` (default: ``fffb`` if present, else the only method);
``policy`` defaults to ``composed``; the bounds are ``at_least``, ``at_most``, ``between``.

===========================  ===================================================================
``runs_done``                number of done runs
``successes``                number of successful runs
``unsuccessful``             number of done runs that are not successes
``success_rate``             successes / done runs
``not_obvious_failure_rate`` the share of done runs that are not obvious failures (the success
                             rule's second reading, ``obvious_failure_below``)
``final_w``                  mean over successful runs of their mean w over the success window
``final_w_unsuccessful``     the same over unsuccessful runs (the paper: "fixed on almost 1")
``peak_w``                   max over episodes of the across-success-runs mean w
``final_score``              IQM (rliable) over done runs of the final-window mean score
``episodes_to_threshold``    median episodes trained until the rolling success-window mean first
                             reaches the threshold, over the runs that reach it
``probability_of_improvement``  P(final score of ``method`` > that of ``relative_to``, a method,
                             default ``fffb``), rliable's
``eval_score``               mean score of ``policy`` under ``failure`` (default ``none``) at the
                             runs' final evaluation
``robustness``               mean score of ``policy`` under ``failure`` / its mean score under
                             ``relative_to`` (a failure, default ``none``) on the same runs and
                             eval seeds, at the final evaluation; not evaluable unless that
                             clean score is positive (a ratio of costs reads backwards)
``ff_minus_fb_robustness``   robustness of ``ff`` minus robustness of ``fb`` under ``failure``
``change``                   mean score of ``policy`` under ``failure`` minus its mean score
                             under ``relative_to``, pairs as ``robustness``: any score sign
``ff_minus_fb_change``       change of ``ff`` minus change of ``fb`` under ``failure`` (> 0: the
                             FF policy loses less)
===========================  ===================================================================

A claim whose data is missing (no such runs, no evaluations, no w) is shown as *not evaluable*
with the reason; an unknown metric name is not evaluable too, and the reason lists these names.
"""

from reports.build import Report, build, cli_main
from reports.claims import METRICS

__all__ = ["METRICS", "Report", "build", "cli_main"]
