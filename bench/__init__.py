"""Benchmarks: each module runs as `python -m bench.NAME`, prints a table and writes JSON.

Every comparison runs both sides in the same run; `--smoke` makes a run of seconds that checks the
benchmark works (CI), never a timing threshold.
"""
