"""One-off studies: calibrations, measurements and the fault-injection harness behind the reports in
``studies/results/`` (and the fault-injection section of ``benchmarks/results/reliability.md``).

Not installed with the package (a source checkout runs them from its root: ``python -m studies.<name>``);
the benchmarks a user reruns are in ``benchmarks``.
"""
