#!/bin/bash
# Each bad input of `hyplan train` and of a corrupt critic / calibration file, run from the
# command line at /work/main; stdout+stderr and the exit status of each.
cd /tmp/c22
rm -rf /tmp/c22/e0 /tmp/c22/init /tmp/c22/run /tmp/c22/ci /tmp/c22/cp /tmp/c22/num /tmp/c22/ray /tmp/c22/ab /tmp/c22/set /tmp/c22/ev_*
H=/work/main/.venv/bin/hyplan
PY=/work/main/.venv/bin/python
CK=/work/main/hyplan/checkpoints
OUT=/tmp/issue22_rows_C.txt
: > $OUT
n=0
row() {  # row "what" cmd...
  n=$((n+1)); local what="$1"; shift
  local shown="" a; for a in "$@"; do case "$a" in *" "*) shown+="'$a' ";; *) shown+="$a ";; esac; done
  { echo "## C$n. $what"; echo "\$ ${shown% }"; } >> $OUT
  timeout 300 "$@" > out.txt 2>&1; local rc=$?
  cat out.txt >> $OUT; echo "[exit $rc]" >> $OUT
}
note() { echo "$*" >> $OUT; }
T="--families S1 --num-envs 2 --rollout-len 16 --minibatches 2 --checkpoint-every 1 --no-record"
# files
echo mine > afile
head -c 2048 /dev/urandom > junk.pt
b=$(stat -c %s $CK/hyplan.pt); head -c $((b/2)) $CK/hyplan.pt > truncated.pt
$PY - <<'PYEOF'
import math, shutil, torch
from pathlib import Path
ck = Path("/work/main/hyplan/checkpoints")
raw = torch.load(ck / "hyplan.pt", weights_only=True)
torch.save({**raw, "schema_version": 99}, "future.pt")
torch.save({**raw, "code_version": "0.0.1"}, "old.pt")
torch.save({"weights": torch.zeros(3)}, "plain.pt")
m = dict(raw["model"]); k = next(k for k, v in m.items() if v.is_floating_point() and v.ndim > 1)
m[k] = m[k].clone(); m[k].view(-1)[0] = math.nan
torch.save({**raw, "model": m}, "nan.pt")
from hyplan.checkpoint import save_checkpoint
from hyplan.models.navppo import NavPPOConfig, make_navppo
small = NavPPOConfig(lstm_hidden=32)
save_checkpoint("small.pt", make_navppo(small).net, small, kind="navppo/navppo")
cal = (ck / "hyplan.crude.json").read_text()
for n, t in {"caljunk": "not json{", "caltrunc": cal[: len(cal) // 3], "calempty": ""}.items():
    shutil.copy(ck / "hyplan.pt", f"{n}.pt"); Path(f"{n}.crude.json").write_text(t)
shutil.copy(ck / "hyplan.pt", "nocal.pt")
PYEOF
mkdir -p onlylog && echo '{"episode": 1}' > onlylog/log.jsonl
mkdir -p junkrun && cp junk.pt junkrun/checkpoint.pt

row "--episodes 0 (the issue's row): refused, no folder made" $H train --episodes 0 --out /tmp/c22/e0
note "\$ ls -d /tmp/c22/e0"; ls -d /tmp/c22/e0 >> $OUT 2>&1
row "--episodes negative" $H train --episodes -3 --out /tmp/c22/e0
row "--init-from a missing file (the issue's row)" $H train --init-from /tmp/c22/nosuch.pt --episodes 1 --out /tmp/c22/init
note "\$ ls -d /tmp/c22/init"; ls -d /tmp/c22/init >> $OUT 2>&1
row "--init-from a folder" $H train --init-from /tmp/c22 --out /tmp/c22/init
row "--init-from random bytes" $H train --init-from /tmp/c22/junk.pt --out /tmp/c22/init
row "--init-from a truncated checkpoint" $H train --init-from /tmp/c22/truncated.pt --out /tmp/c22/init
row "--init-from a checkpoint with a NaN weight" $H train --init-from /tmp/c22/nan.pt --out /tmp/c22/init
row "--init-from a checkpoint of another method (LEADER's)" $H train --method hyplan --init-from $CK/leader.pt --out /tmp/c22/init
row "--init-from NavPPO weights for HyLEAR (another kind)" $H train --method hylear --init-from $CK/navppo.pt --out /tmp/c22/init
row "--init-from a network of other sizes" $H train --init-from /tmp/c22/small.pt --out /tmp/c22/init
row "--init-from with a method that never reads it" $H train --method leader --init-from $CK/navppo.pt --out /tmp/c22/init
note "\$ ls -d /tmp/c22/init"; ls -d /tmp/c22/init >> $OUT 2>&1
row "unknown --method" $H train --method hyplna --out /tmp/c22/m
row "--out on a file" $H train --out /tmp/c22/afile --episodes 1
row "--out under a file" $H train --out /tmp/c22/afile/run --episodes 1
row "--out where the folder cannot be made (/proc; root passes access())" $H train --out /proc/hyplan_run --episodes 1 $T --method navppo
note "\$ cat /tmp/c22/afile"; cat /tmp/c22/afile >> $OUT
row "--resume on an empty folder" $H train --resume --out /tmp/c22/empty
row "--resume on a folder with a log and no checkpoint" $H train --resume --out /tmp/c22/onlylog
row "--resume on a folder whose checkpoint is junk" $H train --resume --out /tmp/c22/junkrun
row "a navppo run of 2 episodes to resume (not an error)" $H train --method navppo --episodes 2 --lr 1e-3 $T --out /tmp/c22/run
row "--resume it as another method, with another --lr" $H train --resume --out /tmp/c22/run --method hyplan --lr 3e-4 --episodes 4
row "--resume it with another --families" $H train --resume --out /tmp/c22/run --families S1 S2 --episodes 4
row "--resume it without raising --episodes" $H train --resume --out /tmp/c22/run --episodes 2
row "--resume and --overwrite together" $H train --resume --overwrite --out /tmp/c22/run
row "--resume with only --out and --episodes: continues with the run's own settings (not an error)" $H train --resume --out /tmp/c22/run --episodes 3
row "a run folder that holds a run, without --resume / --overwrite" $H train --method navppo --episodes 5 $T --out /tmp/c22/run
for spec in "--lr -1" "--lr nan" "--time-budget 0" "--time-budget -1" "--max-trials 0" "--num-scenarios 0" "--max-depth 0" "--max-wall-s -5" "--max-grad-norm 0" "--seed -1" "--gamma 1.5" "--gae-lambda -0.1" "--num-envs 0" "--rollout-len 0" "--threads 0" "--checkpoint-every 0" "--num-collectors 0" "--planner-envs 0" "--entropy-coef -1" "--max-trials 3.7" "--episodes abc"; do
  row "a bad number: $spec" $H train $spec --out /tmp/c22/num
done
note "\$ ls -d /tmp/c22/num"; ls -d /tmp/c22/num >> $OUT 2>&1
row "--backend ray without Ray (ray hidden from this process: sys.modules['ray'] = None)" $PY -c "import sys; sys.modules['ray'] = None; from hyplan.cli import main; sys.exit(main(['train', '--backend', 'ray', '--num-collectors', '2', '--out', '/tmp/c22/ray']))"
note "\$ ls -d /tmp/c22/ray"; ls -d /tmp/c22/ray >> $OUT 2>&1
row "--backend ray for a baseline (its pool is local processes)" $H train --method hyleap --backend ray --num-collectors 2 --out /tmp/c22/ray
row "--backend direct with several collectors" $H train --backend direct --num-collectors 2 --out /tmp/c22/ray
row "several LEADER collectors while recording" $H train --method leader --backend process --num-collectors 2 --out /tmp/c22/ray
row "autobots given options it does not read" $H train --method autobots --ppo-epochs 3 --num-envs 4 --out /tmp/c22/ab
row "autobots --resume" $H train --method autobots --resume --out /tmp/c22/ab
row "--set for a method without settings" $H train --method navppo --set n_step=2 --out /tmp/c22/set
row "--set a field LEADER does not have" $H train --method leader --set bogus=1 --out /tmp/c22/set
row "--set without =" $H train --method hylear --set n_step --out /tmp/c22/set
note "\$ ls -d /tmp/c22/set /tmp/c22/ab"; ls -d /tmp/c22/set /tmp/c22/ab >> $OUT 2>&1
row "--debug shows the traceback (first and last lines)" bash -c "$H train --episodes 0 --out /tmp/c22/e0 --debug 2>&1 | sed -n '1p;\$p'"

# Ctrl-C: SIGINT to the process group after 30 s (sigdfl.py gives the process SIGINT's default action,
# which a background job of a script would otherwise ignore).
n=$((n+1)); note "## C$n. Ctrl-C during HyPlan training (SIGINT to the process group after 30 s), then --resume"
note "\$ $H train --method hyplan --episodes 50 --families S1 --num-scenarios 16 --max-trials 2 --time-budget 30 --max-depth 5 --checkpoint-every 3 --out /tmp/c22/ci   # Ctrl-C"
setsid $PY sigdfl.py $H train --method hyplan --episodes 50 --families S1 --num-scenarios 16 --max-trials 2 --time-budget 30 --max-depth 5 --checkpoint-every 3 --out /tmp/c22/ci > out.txt 2>&1 &
P=$!; sleep 30; kill -INT -$P; wait $P; rc=$?
tr '\r' '\n' < out.txt | grep -v '^train hyplan' >> $OUT; echo "[exit $rc]  (the tqdm bar's lines left out)" >> $OUT
note "\$ wc -l /tmp/c22/ci/log.jsonl"; wc -l < /tmp/c22/ci/log.jsonl >> $OUT
row "resume it" bash -c "$H train --resume --out /tmp/c22/ci --episodes \$(( \$(wc -l < /tmp/c22/ci/log.jsonl) + 1 )) 2>&1 | tr '\r' '\n' | grep -v '^train hyplan'; exit \${PIPESTATUS[0]}"
note "\$ cut -d, -f1 /tmp/c22/ci/log.jsonl   # each episode once"; cut -d, -f1 /tmp/c22/ci/log.jsonl >> $OUT

n=$((n+1)); note "## C$n. Ctrl-C during NavPPO training with two collector processes (SIGINT to the group after 75 s)"
note "\$ $H train --method navppo --backend process --num-collectors 2 --episodes 400 $T --out /tmp/c22/cp   # Ctrl-C"
setsid $PY sigdfl.py $H train --method navppo --backend process --num-collectors 2 --episodes 400 $T --out /tmp/c22/cp > out.txt 2>&1 &
P=$!; sleep 75; kill -INT -$P; wait $P; rc=$?
tr '\r' '\n' < out.txt | grep -v '^train navppo' >> $OUT; echo "[exit $rc]  (the tqdm bar's lines left out)" >> $OUT

# A corrupt critic or calibration file, as `hyplan evaluate` meets it (critic=PATH without .pt).
for c in junk truncated future old plain nan caljunk caltrunc calempty nocal; do
  row "evaluate with critic=$c" $H evaluate --agent hyplan --set critic=/tmp/c22/$c --scenario S1 --limit 1 --split test --max-trials 3 --out /tmp/c22/ev_$c
done
note "\$ ls -d /tmp/c22/ev_*"; ls -d /tmp/c22/ev_* >> $OUT 2>&1
echo "rows: $n"
