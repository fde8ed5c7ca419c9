#!/usr/bin/env bash
# A real one-node SLURM cluster on this machine, for the `slurm` tests and for trying the cluster
# recipe of the README on a laptop: munge, MariaDB + slurmdbd (accounting, so that `sacct`, which
# submitit polls for job states, answers), slurmctld and slurmd; one partition "cpu" holding every
# core, one account "carfollow". Debian 12 (slurm-wlm 22.05), run as root; the packages are
# installed with apt-get when missing.
#
#   tools/slurm-cluster.sh start     # idempotent: a cluster that is up is left as it is
#   tools/slurm-cluster.sh status    # exit 0 when jobs can be submitted and sacct answers
#   tools/slurm-cluster.sh stop      # every daemon started here; job state is kept for the next start
#
# When it cannot start (not root, no apt-get, a failed install, a daemon that dies) it says why on
# one line beginning "slurm-cluster: cannot start:" and exits 2; the tests then skip with that reason.
# SLURM_ACCOUNTING=0 starts without MariaDB/slurmdbd (submitit then logs "Bypassing sacct error" and
# cannot tell a cancelled job from a running one; see the README).
set -uo pipefail

PARTITION=cpu
ACCOUNT=carfollow
CLUSTER=local
LOGS=/var/log/slurm
ACCOUNTING=${SLURM_ACCOUNTING:-1}
DB_PASS=carfollow-local-only  # the database listens on its unix socket only

fail() { echo "slurm-cluster: cannot start: $*" >&2; exit 2; }
say() { echo "slurm-cluster: $*"; }

running() { [ -f "$1" ] && kill -0 "$(cat "$1")" 2>/dev/null; }

node_up() { sinfo -h -p "$PARTITION" -o %t 2>/dev/null | grep -Eq '^(idle|mix|alloc|comp)'; }

accounting_up() { sacct -n -X -S now-1minutes -o JobID >/dev/null 2>&1; }

status() {
  # sinfo retries for ~20 s when no slurmctld answers; the pid files say so at once
  running /run/slurmctld.pid && running /run/slurmd.pid || { say "down (slurmctld/slurmd not running)"; return 1; }
  node_up || { say "down (sinfo: $(sinfo -h -o '%P %t' 2>&1 | head -1))"; return 1; }
  if [ "$ACCOUNTING" = 1 ] && ! accounting_up; then
    say "up, but sacct does not answer: $(sacct -n -X 2>&1 | head -1)"; return 1
  fi
  sinfo; return 0
}

wait_for() {  # seconds, description, command...
  local n=$1 what=$2; shift 2
  for _ in $(seq 1 "$((n * 4))"); do "$@" && return 0; sleep 0.25; done
  return 1
}

install_packages() {
  local want=(slurmctld slurmd slurm-client munge)
  [ "$ACCOUNTING" = 1 ] && want+=(slurmdbd mariadb-server)
  local missing=()
  for p in "${want[@]}"; do dpkg-query -W -f '${Status}' "$p" 2>/dev/null | grep -q 'ok installed' || missing+=("$p"); done
  [ ${#missing[@]} = 0 ] && return 0
  command -v apt-get >/dev/null || fail "${missing[*]} missing and no apt-get (this script knows Debian/Ubuntu only)"
  say "installing ${missing[*]} (apt-get)"
  local t0=$SECONDS
  apt-get update -qq >"$LOGS/apt.log" 2>&1 || fail "apt-get update failed: $(tail -1 "$LOGS/apt.log")"
  DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >>"$LOGS/apt.log" 2>&1 \
    || fail "apt-get install ${missing[*]} failed: $(tail -1 "$LOGS/apt.log")"
  say "installed in $((SECONDS - t0)) s"
}

write_configs() {
  local host mem
  host=$(hostname -s)
  mem=$(( $(free -m | awk '/Mem:/ {print $2}') * 8 / 10 ))
  mkdir -p /etc/slurm /var/spool/slurmctld /var/spool/slurmd "$LOGS"
  local acct="AccountingStorageType=accounting_storage/none"
  if [ "$ACCOUNTING" = 1 ]; then
    acct="AccountingStorageType=accounting_storage/slurmdbd
AccountingStorageHost=localhost"
  fi
  cat > /etc/slurm/slurm.conf <<CONF
# written by carfollow's tools/slurm-cluster.sh
ClusterName=$CLUSTER
SlurmctldHost=$host
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SchedulerType=sched/backfill
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=$LOGS/slurmctld.log
SlurmdLogFile=$LOGS/slurmd.log
ReturnToService=2
MpiDefault=none
JobAcctGatherType=jobacct_gather/none
$acct
# a cancelled/preempted job's state stays visible to sacct and squeue long enough for submitit
MinJobAge=300
NodeName=$host CPUs=$(nproc) RealMemory=$mem State=UNKNOWN
PartitionName=$PARTITION Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
  if [ "$ACCOUNTING" = 1 ]; then
    cat > /etc/slurm/slurmdbd.conf <<CONF
# written by carfollow's tools/slurm-cluster.sh
AuthType=auth/munge
DbdHost=localhost
SlurmUser=root
PidFile=/run/slurmdbd.pid
LogFile=$LOGS/slurmdbd.log
StorageType=accounting_storage/mysql
StorageHost=localhost
StorageUser=slurm
StoragePass=$DB_PASS
StorageLoc=slurm_acct_db
CONF
    chmod 600 /etc/slurm/slurmdbd.conf
  fi
}

start_munge() {
  [ -f /etc/munge/munge.key ] || dd if=/dev/urandom bs=1 count=1024 of=/etc/munge/munge.key 2>/dev/null
  mkdir -p /run/munge
  chown -R munge:munge /etc/munge /run/munge /var/lib/munge /var/log/munge 2>/dev/null
  chmod 400 /etc/munge/munge.key
  running /run/munge/munged.pid || runuser -u munge -- /usr/sbin/munged || fail "munged did not start (see /var/log/munge/munged.log)"
  wait_for 10 munge munge -n -s 1 >/dev/null 2>&1 || fail "munge does not answer (see /var/log/munge/munged.log)"
}

start_database() {
  if ! mariadb-admin ping >/dev/null 2>&1; then
    mkdir -p /run/mysqld && chown mysql:mysql /run/mysqld
    setsid /usr/sbin/mariadbd --user=mysql --skip-networking --pid-file=/run/mysqld/mysqld.pid \
      >"$LOGS/mariadb.log" 2>&1 < /dev/null &
    wait_for 30 mariadb mariadb-admin ping >/dev/null 2>&1 || fail "MariaDB did not start: $(tail -1 "$LOGS/mariadb.log")"
  fi
  mariadb -e "CREATE USER IF NOT EXISTS 'slurm'@'localhost' IDENTIFIED BY '$DB_PASS';
              GRANT ALL ON slurm_acct_db.* TO 'slurm'@'localhost';" 2>"$LOGS/mariadb-setup.log" \
    || fail "MariaDB user for slurmdbd: $(tail -1 "$LOGS/mariadb-setup.log")"
  running /run/slurmdbd.pid || /usr/sbin/slurmdbd || fail "slurmdbd did not start: $(tail -1 "$LOGS/slurmdbd.log")"
  wait_for 30 slurmdbd sacctmgr -n list cluster >/dev/null 2>&1 || fail "slurmdbd does not answer: $(tail -1 "$LOGS/slurmdbd.log")"
}

start_slurm() {
  running /run/slurmctld.pid || /usr/sbin/slurmctld || fail "slurmctld did not start: $(tail -1 "$LOGS/slurmctld.log")"
  running /run/slurmd.pid || /usr/sbin/slurmd || fail "slurmd did not start: $(tail -1 "$LOGS/slurmd.log")"
  wait_for 60 node node_up || fail "the node is not up after 60 s: $(sinfo -h -o '%t %E' 2>&1 | head -1); see $LOGS/"
  # a node left DOWN/DRAIN by an earlier run that died
  scontrol update nodename="$(hostname -s)" state=resume >/dev/null 2>&1 || true
}

add_account() {
  [ "$ACCOUNTING" = 1 ] || return 0
  wait_for 30 cluster sh -c "sacctmgr -n -P list cluster format=cluster | grep -qx $CLUSTER" \
    || fail "slurmctld did not register cluster $CLUSTER with slurmdbd: $(tail -1 "$LOGS/slurmctld.log")"
  sacctmgr -n -P list account format=account | grep -qx "$ACCOUNT" \
    || sacctmgr -i add account "$ACCOUNT" Cluster="$CLUSTER" Description="carfollow tests" >/dev/null \
    || fail "sacctmgr add account $ACCOUNT failed"
  sacctmgr -n -P list assoc account="$ACCOUNT" user="$(id -un)" format=user | grep -qx "$(id -un)" \
    || sacctmgr -i add user "$(id -un)" Account="$ACCOUNT" >/dev/null \
    || fail "sacctmgr add user $(id -un) failed"
  wait_for 30 accounting accounting_up || fail "sacct does not answer: $(sacct -n -X 2>&1 | head -1)"
}

start() {
  [ "$(id -u)" = 0 ] || fail "needs root (uid $(id -u)); run it as root or with sudo"
  local t0=$SECONDS
  mkdir -p "$LOGS"
  if command -v sinfo >/dev/null && status >/dev/null 2>&1; then say "already up"; sinfo; return 0; fi
  install_packages
  write_configs
  start_munge
  [ "$ACCOUNTING" = 1 ] && start_database
  start_slurm
  add_account
  say "up in $((SECONDS - t0)) s (partition $PARTITION, account $ACCOUNT, accounting $([ "$ACCOUNTING" = 1 ] && echo on || echo off); logs in $LOGS)"
  sinfo
}

stop_pid() {  # pidfile name
  running "$1" || return 0
  local pid; pid=$(cat "$1")
  kill "$pid" 2>/dev/null
  wait_for 20 "$2" sh -c "! kill -0 $pid 2>/dev/null" || { kill -9 "$pid" 2>/dev/null; say "$2 killed"; }
}

stop() {
  [ "$(id -u)" = 0 ] || { echo "slurm-cluster: stop needs root" >&2; exit 2; }
  stop_pid /run/slurmd.pid slurmd
  stop_pid /run/slurmctld.pid slurmctld
  stop_pid /run/slurmdbd.pid slurmdbd
  stop_pid /run/mysqld/mysqld.pid mariadb
  stop_pid /run/munge/munged.pid munged
  say "stopped"
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) status ;;
  *) echo "usage: $0 start|stop|status" >&2; exit 64 ;;
esac
