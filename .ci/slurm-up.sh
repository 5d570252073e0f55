#!/usr/bin/env bash
# Installs (if needed) and starts a single-node Slurm for the sweep test, as
# ../shared/notes/slurm.md describes: munged, slurmctld and slurmd, no systemd, no cgroups.
# Prints the directory whose slurm.conf is in use; export SLURM_CONF=<dir>/slurm.conf.
set -euo pipefail
if ! command -v sbatch > /dev/null || ! command -v slurmctld > /dev/null; then
  apt-get update -qq > /dev/null
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends slurmctld slurmd slurm-client munge > /dev/null
fi
S=$(mktemp -d /tmp/stepstone-slurm.XXXXXX)
mkdir -p "$S/state" "$S/spool"
H=$(hostname -s)
cat > "$S/slurm.conf" <<CONF
ClusterName=ci
SlurmctldHost=$H(127.0.0.1)
SlurmUser=slurm
AuthType=auth/munge
StateSaveLocation=$S/state
SlurmdSpoolDir=$S/spool
SlurmctldPidFile=$S/slurmctld.pid
SlurmdPidFile=$S/slurmd.pid
SlurmctldLogFile=$S/slurmctld.log
SlurmdLogFile=$S/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
MpiDefault=none
ReturnToService=2
NodeName=$H NodeAddr=127.0.0.1 CPUs=$(nproc) State=UNKNOWN
PartitionName=ci Nodes=$H Default=YES MaxTime=INFINITE State=UP
CONF
chown -R slurm:slurm "$S"
mkdir -p /run/munge && chown munge:munge /run/munge
pgrep -x munged > /dev/null || runuser -u munge -- /usr/sbin/munged
export SLURM_CONF="$S/slurm.conf"
/usr/sbin/slurmctld
/usr/sbin/slurmd
for _ in $(seq 100); do
  [ "$(sinfo -h -o %T 2> /dev/null | head -n 1)" = idle ] && break
  sleep 0.1
done
[ "$(sinfo -h -o %T | head -n 1)" = idle ] || { echo "slurm did not come up" >&2; cat "$S"/*.log >&2; exit 1; }
echo "$S"
