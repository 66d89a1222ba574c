#!/bin/sh
# Makes the tiny measurement table and the tiny trained picnn-mpc pair that the fast tests read
# instead of training their own: tiny-table.csv (three simulated summer days at 20-minute rows),
# tiny-picnn-mpc-20.json and tiny-picnn-mpc-180.json (one epoch, two hidden layers of three).
#
#   tests/data/make-tiny-pair.sh [DIR]     (DIR defaults to tests/data)
#
# PYTHON names the interpreter (default: the repository's .venv). Run it again after a change to
# the table or artifact format; tests/test_fuzz_files.py checks that it still makes these files.
set -eu

here=$(cd "$(dirname "$0")" && pwd)
out=$(cd "${1:-$here}" && pwd)
python=${PYTHON:-$here/../../.venv/bin/python}

cd "$out"  # relative names: the artifacts record "tiny-table.csv", not a directory of this machine
"$python" -m service.cli simulate-data --out tiny-table.csv --start 2021-05-01 --days 3 \
    --seed 2 --mode cooling --resolution-minutes 20
rm -f tiny-table.summary.json
for minutes in 20 180; do
    "$python" -m service.cli train --data tiny-table.csv --arch picnn --variant mpc \
        --step-minutes "$minutes" --epochs 1 --hidden 3,3 --seed 0 \
        --out "tiny-picnn-mpc-$minutes.json" > /dev/null
done
