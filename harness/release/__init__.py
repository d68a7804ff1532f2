"""Named releases and every build against the last one in the same run.

Owns the release store (:mod:`harness.release.store`: ``blendbench release tag/list/show``, a named set of
artifact files kept by sha256 with their manifest, runtime versions and machine ISA) and the release A/B
(:mod:`harness.release.ab`: each current file timed against its counterpart in the baseline release,
alternating invoke by invoke in one worker process, with a verdict per row; :mod:`harness.release.ab_worker`
is that worker). May import the top-level utilities and backends, workers, gate, timing, history and imports;
the report, the nightly and the commands import it.
"""
