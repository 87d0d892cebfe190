#!/usr/bin/env bash
# The Slurm path of `vdfp-gpu sweep`, tested for real: installs Debian's Slurm
# packages if needed, starts a single-node cluster on this machine (munge,
# slurmctld, slurmd; ProctrackType=proctrack/linuxproc, TaskPlugin=task/none),
# submits the smoke suite's quick form as one job array, waits for it, checks
# that every run finished and that `vdfp-gpu report` reads them; then runs a
# job into its time limit (held at a step until Slurm's warning signal) and
# checks that it checkpointed there and that its resubmission finishes with
# the same bits as an uninterrupted run; then stops the daemons. Needs root (it writes /etc/slurm/slurm.conf). Called by
# scripts/test.sh when VDFP_SLURM_CHECK=1 (as .ci/run does).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
# VDFP_BIN: another build to check (default: this checkout's release build).
BIN="${VDFP_BIN:-$ROOT/target/release/vdfp-gpu}"
log() { printf '[slurm-check] %s\n' "$*"; }
die() { printf '[slurm-check] error: %s\n' "$*" >&2; exit 1; }

[ "$(id -u)" = 0 ] || die "needs root to configure and start a Slurm cluster"
[ -x "$BIN" ] || die "$BIN is not built (scripts/test.sh builds it)"
if ! command -v sbatch >/dev/null || ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
    log "installing slurm-wlm and munge from Debian"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi

host=$(hostname -s)
cpus=$(nproc)
mem=$(awk '/MemTotal/ { printf "%d", $2 / 1024 * 0.8 }' /proc/meminfo)
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm /run/munge
conf=/etc/slurm/slurm.conf
[ -f "$conf" ] && ! grep -q "written by vdfp-gpu" "$conf" && die "$conf exists and was not written by this script; not touching a real cluster"
cat > "$conf" <<CONF
# written by vdfp-gpu scripts/slurm_check.sh: a single-node test cluster
ClusterName=vdfp-check
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
JobAcctGatherType=jobacct_gather/none
MpiDefault=none
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=check Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF

cleanup() {
    log "stopping the daemons"
    pkill -x slurmd 2>/dev/null || true
    pkill -x slurmctld 2>/dev/null || true
    pkill -x munged 2>/dev/null || true
    for _ in $(seq 20); do
        pgrep -x slurmctld >/dev/null || pgrep -x slurmd >/dev/null || break
        sleep 0.5
    done
}
trap cleanup EXIT

if [ ! -s /etc/munge/munge.key ]; then
    dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key status=none
fi
chown munge:munge /etc/munge/munge.key /run/munge 2>/dev/null || true
chmod 400 /etc/munge/munge.key
pgrep -x munged >/dev/null || runuser -u munge -- /usr/sbin/munged
pgrep -x slurmctld >/dev/null || slurmctld
pgrep -x slurmd >/dev/null || slurmd
for _ in $(seq 60); do
    sinfo -h -o '%t' 2>/dev/null | grep -qE '^(idle|mix|alloc)' && break
    sleep 1
done
sinfo -h -o '%t' | grep -qE '^(idle|mix|alloc)' || { sinfo || true; tail -20 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log || true; die "the node did not come up"; }
log "cluster up: $(sinfo -h -o '%P %D %t %c')"

out=$(mktemp -d /tmp/vdfp-slurm-check.XXXXXX)
log "submitting the smoke suite (quick) to Slurm, sweep folder $out"
"$BIN" sweep smoke --quick --out "$out" --device cpu --slurm --time 00:10:00 --wait
unfinished=$("$BIN" sweep smoke --quick --out "$out" --list | grep -vc Finished || true)
[ "$unfinished" = 0 ] || { "$BIN" sweep smoke --quick --out "$out" --list; cat "$out"/logs/slurm-*.log || true; die "$unfinished runs did not finish"; }
"$BIN" report "$out"
grep -q "| InvertedPendulum-v5 | PPO | 2 |" "$out/report/results.md" || die "the report lacks the runs"
ls "$out"/logs/slurm-*.log >/dev/null || die "no Slurm task logs"
log "ok: every array task ran its run; report in $out/report"

# The time limit: a run held at step 1000 (VDFP_PAUSE_AT_STEP) until Slurm's
# warning signal, 120 s before a 3-minute limit, must checkpoint there (it
# checkpoints nowhere else: checkpoint_every = 0); its
# resubmission must resume and end with the bits of a run never interrupted.
limit=$(mktemp -d /tmp/vdfp-slurm-limit.XXXXXX)
cat > "$limit/limit.toml" <<GRID
base = "$ROOT/configs/tiny.toml"
seeds = [1]
[set]
algo = "ddpg"
total_steps = 3000
ddpg.random_steps = 500
run.checkpoint_every = 0
GRID
log "a job held at step 1000 runs into its 3-minute time limit"
VDFP_PAUSE_AT_STEP=1000 "$BIN" sweep "$limit/limit.toml" --out "$limit/slurm" --device cpu --slurm --time 00:03:00 --wait || true
listed=$("$BIN" sweep "$limit/limit.toml" --out "$limit/slurm" --list)
echo "$listed" | grep -q "Interrupted" || { echo "$listed"; cat "$limit"/slurm/logs/* || true; die "the time-limited run did not checkpoint on Slurm's warning signal"; }
run_folder() { find "$1/runs" -mindepth 2 -maxdepth 2 -type d | head -1; }
grep -q "paused at step 1000" "$limit"/slurm/logs/*.log || die "the run never reached step 1000"
# Slurm's own SIGTERM at the limit would reach it too, 30 s before SIGKILL; the warning must come first.
if grep -q "DUE TO TIME LIMIT" "$limit"/slurm/logs/*.log; then
    cat "$limit"/slurm/logs/*.log
    die "the run was still going at its time limit: the warning signal (--signal=B:TERM@120) did not reach it"
fi
log "checkpointed at the warning signal: $(echo "$listed" | tail -1 | tr -s ' ')"
env -u VDFP_PAUSE_AT_STEP "$BIN" sweep "$limit/limit.toml" --out "$limit/slurm" --device cpu --slurm --time 00:10:00 --wait
"$BIN" sweep "$limit/limit.toml" --out "$limit/slurm" --list | grep -q Finished || die "the resubmitted run did not finish"
"$BIN" sweep "$limit/limit.toml" --out "$limit/reference" --device cpu >/dev/null
resumed=$(run_folder "$limit/slurm")
reference=$(run_folder "$limit/reference")
grep -q '"kind": "resume"' "$resumed/run.json" || die "run.json records no resume"
# Every logged value but the throughput and wall-clock columns (the last two), and every evaluation.
cmp <(cut -d, -f1-7 "$resumed/metrics.csv") <(cut -d, -f1-7 "$reference/metrics.csv") || die "the resumed run's metrics differ from an uninterrupted run's"
cmp "$resumed/eval.csv" "$reference/eval.csv" || die "the resumed run's evaluations differ from an uninterrupted run's"
"$BIN" export "$resumed" --onnx "$limit/resumed.onnx" >/dev/null
"$BIN" export "$reference" --onnx "$limit/reference.onnx" >/dev/null
cmp "$limit/resumed.onnx" "$limit/reference.onnx" || die "the resumed run's final actor differs from an uninterrupted run's"
log "ok: the time-limited job checkpointed at its warning signal, and its resubmission ended with the uninterrupted run's bits"
