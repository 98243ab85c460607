#!/usr/bin/env bash
# One sitting, the sweep stopped: the suite before the house (b65b61c, serial, as its make test)
# and after (a fresh clone of main: .ci/run, whose make test prints pytest's time; then make test-fast).
set -u
out=/work/timing; mkdir -p $out
nproc > $out/nproc; lscpu > $out/lscpu; date -u +%FT%TZ > $out/start
cd /tmp/dur && git log --oneline -1 > $out/before.commit
/usr/bin/time -f "%e s wall" -o $out/before.time make test > $out/before.log 2>&1
rm -rf /tmp/fresh && git clone -q /work/main /tmp/fresh && cd /tmp/fresh && git log --oneline -1 > $out/after.commit
/usr/bin/time -f "%e s wall" -o $out/ci.time bash .ci/run > $out/ci.log 2>&1; echo "rc=$?" >> $out/ci.time
/usr/bin/time -f "%e s wall" -o $out/fast.time make test-fast > $out/fast.log 2>&1
date -u +%FT%TZ > $out/end
