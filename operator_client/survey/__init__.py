"""The reference study's perceived-smoothness survey as a tool (``mmt survey``).

* :mod:`.design` - shapes, tolerances, conditions, order, repeats; the trial sequence;
* :mod:`.results` - the append-only results CSV (anonymous, synced per answer);
* :mod:`.state` - consent -> trials -> done as a state machine (resume, stop);
* :mod:`.analysis` - Fig. 10, per-participant thresholds, logistic fit;
* :mod:`.ui` - the browser panels (viser) and :mod:`.runner` - the haptic loop.

The first four know nothing of browsers or devices and are tested on their own.
"""
