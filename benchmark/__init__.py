"""The benchmark layer: evaluating, comparing and reporting baselines and agents alike.

* :mod:`.evaluate` / :mod:`.compare`: the ``slidercrank evaluate`` and ``compare`` commands;
* :mod:`.reporting`: tables, CSV / JSON files and figures of evaluations;
* :mod:`.cli`: the ``slidercrank`` command line (sub-commands imported lazily).

The protocol itself (seeded rollouts, metrics) is :mod:`slidercrank_env.evaluation`.
"""
