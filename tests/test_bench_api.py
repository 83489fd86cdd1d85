"""bench-api reads wrk's report as wrk writes it (the sample is wrk 4.1's --latency output)."""

from __future__ import annotations

from bench.api import parse_wrk

SAMPLE = """Running 8s test @ http://127.0.0.1:40000/ping
  2 threads and 50 connections
  Thread Stats   Avg      Stdev     Max   +/- Stdev
    Latency     9.61ms    2.10ms  40.12ms   88.00%
    Req/Sec     2.61k   210.00     3.02k    70.00%
  Latency Distribution
     50%    9.21ms
     75%   10.00ms
     90%   11.50ms
     99%  812.00us
  41600 requests in 8.00s, 5.90MB read
  Socket errors: connect 0, read 2, write 0, timeout 1
  Non-2xx or 3xx responses: 3
Requests/sec:   5200.00
Transfer/sec:    755.00KB
"""


def test_a_wrk_report_becomes_a_row() -> None:
    row = parse_wrk("ceiling GET /ping", 50, SAMPLE)
    assert (row.rate, row.p50_ms, row.p99_ms, row.errors) == (5200.0, 9.21, 0.812, 6)
    empty = parse_wrk("x", 1, "Requests/sec: 10.5\n")
    assert empty.rate == 10.5 and empty.errors == 0 and empty.p50_ms != empty.p50_ms  # nan
