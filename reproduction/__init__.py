"""The seed paper's studies, re-run on the model (``slidercrank reproduce``).

* :mod:`.open_loop` - Figs. 2-4 and 9: the free crank under constant motor torques.
* :mod:`.constant_speed` - Figs. 5-7: frequency responses, the phase plane at Omega = 1 and
  the critical speed at imposed crank speed.
* :mod:`.closed_loop` - Figs. 10-13: feedback linearization and sliding mode on the
  Gymnasium environments.
* :mod:`.simulate` - the batched simulations they share; :mod:`.settings` - every grid and
  horizon; :mod:`.report` - claim checks and REPORT.md.

Each study module has ``compute(settings, progress=None)``, ``figures(result, out)`` and
tuples of claim-check functions ``result -> ClaimCheck``.
"""
