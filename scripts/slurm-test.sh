#!/usr/bin/env bash
# Integration test of `cuqds slurm` on a real single-node Slurm cluster on this
# machine (Debian's slurm-wlm and munge, configured and started here, stopped at the
# end). Submits a 4-shard matrix with the generated scripts, waits for the array and
# the dependent merge job, and checks that the merged summary.json equals an
# unsharded run's byte for byte. Needs root (it writes /etc/slurm and starts daemons).
# Usage: bash scripts/slurm-test.sh        (after `bash scripts/setup.sh`)
set -euo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)

if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  apt-get update -qq
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq slurm-wlm munge >/dev/null
fi
cargo build --release --quiet --bin cuqds
bin="$repo/target/release/cuqds"

work=$(mktemp -d /tmp/cuqds-slurm.XXXXXX)
cleanup() {
  scancel --full --quiet -u root 2>/dev/null || true
  pkill -x slurmd 2>/dev/null || true
  pkill -x slurmctld 2>/dev/null || true
  pkill -x munged 2>/dev/null || true
}
trap cleanup EXIT

# munge: a key and the daemon.
mkdir -p /etc/munge /var/lib/munge /var/log/munge /run/munge
[ -s /etc/munge/munge.key ] || dd if=/dev/urandom of=/etc/munge/munge.key bs=1024 count=1 status=none
chown -R munge:munge /etc/munge /var/lib/munge /var/log/munge /run/munge 2>/dev/null || true
chmod 0400 /etc/munge/munge.key
pgrep -x munged >/dev/null || runuser -u munge -- /usr/sbin/munged

# slurm: one node (this machine), one partition.
host=$(hostname -s)
cpus=$(nproc)
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 / 2 ))
mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
cat > /etc/slurm/slurm.conf <<CONF
ClusterName=cuqds-test
SlurmctldHost=$host
SlurmUser=root
AuthType=auth/munge
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
SchedulerType=sched/backfill
JobAcctGatherType=jobacct_gather/none
ReturnToService=2
MpiDefault=none
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=test Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
pgrep -x slurmctld >/dev/null || slurmctld -i
pgrep -x slurmd >/dev/null || slurmd
for _ in $(seq 60); do
  sinfo -h -o %T 2>/dev/null | grep -qE 'idle|mixed' && break
  sleep 1
done
sinfo

# Four training groups (one per sigma value), so each of the four shards has work.
config="$work/slurm-matrix.yaml"
sed -n '/^name:/,$p' "$repo/configs/regression.yaml" | sed 's/^name: regression/name: slurm-matrix/' > "$config"
cat >> "$config" <<'YAML'
  estimator:
    - {name: constant, params: {value: 1}}
    - {name: constant, params: {value: 2}}
    - {name: constant, params: {value: 3}}
    - {name: constant, params: {value: 4}}
YAML
start=$(date +%s)
"$bin" slurm "$config" --shards 4 --out "$work/sharded" --cpus 1 --mem 1G --time 00:20:00
bash "$work/sharded/slurm/submit.sh"
for _ in $(seq 600); do
  [ -z "$(squeue -h -o %i)" ] && break
  sleep 1
done
echo "slurm jobs finished in $(( $(date +%s) - start )) s"
for i in 1 2 3 4; do
  [ -f "$work/sharded/shards/$i/summary.json" ] || { echo "FAIL: shard $i did not finish"; cat "$work"/sharded/slurm/*.log; exit 1; }
done
[ -f "$work/sharded/summary.json" ] || { echo "FAIL: no merged summary"; cat "$work"/sharded/slurm/*.log; exit 1; }

"$bin" run "$config" --out "$work/plain" --quiet >/dev/null
if cmp -s "$work/plain/summary.json" "$work/sharded/summary.json"; then
  echo "1 passed, 0 failed: merged 4-shard Slurm run equals the unsharded summary"
else
  echo "0 passed, 1 failed: merged summary differs"; diff "$work/plain/summary.json" "$work/sharded/summary.json" | head; exit 1
fi
