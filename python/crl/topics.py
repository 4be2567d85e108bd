"""The topics a watcher reads, relative to ``crl/{run}/``: generated from proto/src/keys.rs
(``CRL_WRITE_TOPICS=1 cargo test -p crl-proto topics`` writes this file; the same test fails
when it is out of date). Do not edit."""

ROOT = "crl/{run}"
STATUS = "status"
ROW = "metrics/row"
MATRIX = "metrics/success_matrix"
LEARNER = "metrics/learner"
METRICS_ALL = "metrics/**"
