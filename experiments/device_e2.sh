#!/usr/bin/env bash
# experiments/e2_grid.py on a GPU machine, across several shell sessions of at most ~10 min each:
#
#   bash experiments/device_e2.sh start [WAIT_S]   # demos, the dataset cache, then e2_grid.py, in
#                                                  # the background (setsid), then waits WAIT_S
#   bash experiments/device_e2.sh wait [WAIT_S]    # waits for it again
#
# Each call ends by packing runs/e2 (without checkpoints) into $PACK_DIR/e2.tgz when PACK_DIR is
# set, so a machine lost between calls loses only what ran since. CONFIG, DATA, EPISODES (demos), PARALLEL, GRID_ARGS:
# a dry run here with NO_WHEELS=1 PYTHON=.venv/bin/python CONFIG=tiny EPISODES=4
# GRID_ARGS="--episodes 2 --max-steps 30 train.num_steps=4".
# LEVELS="high:2 mid:4": E1 instead, one e2_grid.py per timing level and K side by side (the
# level's demos into data/e1-LEVEL-kK, runs into runs/e1-LEVEL-kK, training seed 0), no E2.
# CELLS=experiments/e3_cells.txt: one e2_grid.py per line of that file (NAME, then its arguments;
# demos into data/NAME, runs into runs/NAME), side by side, no E2.
set -u
source "$(dirname "$0")/device_env.sh" || exit 1
CONFIG=${CONFIG:-cpu} DATA=${DATA:-data/e2-screw} E2=${E2:-runs/e2}
mkdir -p "$E2/logs"
if [ -n "${CELLS:-}" ]; then  # a file of cells, one a line: NAME, then e2_grid.py's arguments
    DRIVER="" OUTS=""
    while read -r name args; do
        case "$name" in ''|'#'*) continue ;; esac
        o=runs/$name OUTS="$OUTS $o"
        DRIVER="$DRIVER $PY experiments/e2_grid.py $args --out $o --config $CONFIG --data data/$name --stages demos train study clock --parallel ${PARALLEL:-4} ${GRID_ARGS:-} > $E2/logs/$name.log 2>&1 &"
    done < "$CELLS"
    DRIVER="$DRIVER rc=0; for p in \$(jobs -p); do wait \$p || rc=1; done; echo \$rc > $E2/exit"  # 1: a cell failed
elif [ -n "${LEVELS:-}" ]; then
    DRIVER="" OUTS=""
    for lk in $LEVELS; do
        l=${lk%%:*} k=${lk##*:} o=runs/e1-$l-k$k OUTS="$OUTS $o"
        DRIVER="$DRIVER $PY experiments/e2_grid.py --out $o --seeds 0 --config $CONFIG --data data/e1-$l-k$k --level $l --cycles $k --stages demos train study clock --parallel ${PARALLEL:-4} ${GRID_ARGS:-} > $E2/logs/e1-$l-k$k.log 2>&1 &"
    done
    DRIVER="$DRIVER rc=0; for p in \$(jobs -p); do wait \$p || rc=1; done; echo \$rc > $E2/exit"  # 1: a level failed
else
    OUTS=$E2
    DRIVER="$PY -m cfgdp_jax.cli demos --config $CONFIG --data $DATA -n ${EPISODES:-200} --no-progress > $E2/logs/demos.log 2>&1 &&
        $PY -c 'from cfgdp_jax import runtime; runtime.setup_environment(); from cfgdp_jax.data.dataset import load_dataset; load_dataset(\"$DATA\", workers=8)' > $E2/logs/cache.log 2>&1 &&
        $PY experiments/e2_grid.py --out $E2 --config $CONFIG --data $DATA --parallel ${PARALLEL:-6} ${GRID_ARGS:-}
        echo \$? > $E2/exit"
fi
if [ "${1:-wait}" = start ] && [ ! -f "$E2/started" ]; then
    touch "$E2/started"
    setsid nohup bash -c "$DRIVER" > "$E2/driver.log" 2>&1 < /dev/null &
fi
t0=$SECONDS
while [ ! -f "$E2/exit" ] && [ $((SECONDS - t0)) -lt "${2:-540}" ]; do sleep 10; done
echo "--- after $((SECONDS - t0)) s; exit: $(cat "$E2/exit" 2>/dev/null || echo running)"
tail -n 25 "$E2/driver.log"
for o in $OUTS; do for f in "$o"/logs/*.log; do echo "== $f"; tail -n 2 "$f"; done; done
nvidia-smi --query-gpu=utilization.gpu,memory.used --format=csv,noheader 2>/dev/null
[ -n "${PACK_DIR:-}" ] && tar czf "$PACK_DIR/e2.tgz" --exclude=checkpoints --exclude='*.npz' "$E2" $OUTS
exit 0
