"""The study tooling behind `python tools/report.py`, one room a file, listed from the bottom up: a room
imports only the rooms before it and tools/declared_tests.py (the declared statistics, below them all).

    runs         reading run folders: each run's records, the code versions they name
    aggregates   rliable's IQM and probability of improvement, with their stratified-bootstrap CIs
    groups       runs grouped by env, method and preset: the scores, the labels, the factor sweep's runs
    cells        how a number is written in a table: intervals, p-values, the IQM cell, a header
    robustness   the rows that re-read the primary tests: the normalisation checks, each env left out
    designs      the study designs, each declared in one place: its Holm family, scales, page, robustness
    comparisons  the tests' tables: a variant against its base, pooled (primary, secondary) and per env
    tables       the descriptive tables: Tables 2-4, the aggregates, the factor sweep, the pairing check
    figures      the figures of a study
    pages        a study's results.md and its README block
    front        the front page's table of every study's primary tests
    measures     what is measured rather than read: the random policy's return, an agent's act check
    cli          the command line of tools/report.py
"""

import os
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))  # ppo_ms.py, results/
sys.path.insert(0, ROOT)
