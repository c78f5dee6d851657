#!/usr/bin/env bash
# A one-node Slurm on this machine, for trying deploy/slurm/saavn.sbatch (and for its test): munge, slurmctld
# and slurmd started as root with their state under one directory; the node is this host with all its CPUs,
# oversubscribed so a job's steps can share them.
#
#   sudo deploy/slurm/single-host.sh start [DIR]   # prints: export SLURM_CONF=DIR/slurm.conf
#   sudo deploy/slurm/single-host.sh stop  [DIR]
#
# Needs the Debian packages slurm-wlm and munge. A real cluster has its own slurm.conf: this script is not for one.
set -euo pipefail
cmd=${1:-start}
dir=$(realpath -m "${2:-/tmp/saavn-slurm}")
conf=$dir/slurm.conf
die() { echo "error: $*" >&2; exit 1; }

stop() {
  for d in slurmd slurmctld; do
    [ -f "$dir/$d.pid" ] && kill "$(cat "$dir/$d.pid")" 2>/dev/null || true
  done
  sleep 1
}

case $cmd in
  stop) stop; exit 0 ;;
  start) ;;
  *) die "usage: $0 start|stop [DIR]" ;;
esac
[ "$(id -u)" -eq 0 ] || die "the Slurm daemons run as root here (start this with sudo)"
for b in munged slurmctld slurmd sbatch; do command -v "$b" >/dev/null || die "$b not found (apt-get install slurm-wlm munge)"; done

mkdir -p "$dir/spool/ctld" "$dir/spool/d" "$dir/log"
host=$(hostname -s)
cpus=$(nproc)
mem=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 512 ))
cat > "$conf.tmp" <<CONF
ClusterName=saavn-local
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
StateSaveLocation=$dir/spool/ctld
SlurmdSpoolDir=$dir/spool/d
SlurmctldPidFile=$dir/slurmctld.pid
SlurmdPidFile=$dir/slurmd.pid
SlurmctldLogFile=$dir/log/slurmctld.log
SlurmdLogFile=$dir/log/slurmd.log
SlurmctldPort=${SAAVN_SLURMCTLD_PORT:-6817}
SlurmdPort=${SAAVN_SLURMD_PORT:-6818}
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
ReturnToService=2
JobRequeue=1
KillWait=30
MinJobAge=300
InactiveLimit=0
SlurmctldTimeout=30
SlurmdTimeout=60
MpiDefault=none
NodeName=$host CPUs=$cpus RealMemory=$mem State=UNKNOWN
PartitionName=debug Nodes=$host Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE
CONF
mv "$conf.tmp" "$conf"

if ! pgrep -x munged >/dev/null; then
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  [ -s /etc/munge/munge.key ] || mungekey --create --keyfile=/etc/munge/munge.key
  chown -R munge:munge /etc/munge /run/munge /var/log/munge /var/lib/munge 2>/dev/null || true
  su -s /bin/sh munge -c munged 2>/dev/null || munged --force
fi
stop
export SLURM_CONF=$conf
slurmctld -f "$conf"
slurmd -f "$conf"
for _ in $(seq 60); do
  if sinfo -h -o %T 2>/dev/null | grep -qE '^(idle|mixed|allocated)'; then
    echo "export SLURM_CONF=$conf"
    exit 0
  fi
  sleep 1
done
die "slurm did not come up within 60 s (see $dir/log)"
