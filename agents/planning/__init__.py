"""MPPI and what it plans with, no learned part: the solver (``mppi``), the paper's driving cost
(``driving_cost``), and the planners that wrap any policy as MPPI's prior (``mppi_policy``)."""
