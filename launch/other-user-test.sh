#!/usr/bin/env bash
# Another Unix user on the host can neither read a run's transitions, nor
# inject any, nor disturb the run through a file it may write (issue 10,
# item 6). Needs root: it creates a system user, runs a short training of
# configs/smoke.toml (launch/local.sh, 2 actors) as the invoking user, and
# while the run goes on tries, as the other user:
#   1. to read or write each of iceoryx2's files in /dev/shm (the run's
#      segments are 0600; iceoryx2 0.10 creates its global management
#      segment, its node-id counter, 0666, which the first node of a user
#      closes: protocol::transport::restrict_global_segments);
#   2. to list or write iceoryx2's directories under /tmp/iceoryx2 (0750);
#   3. to publish transitions into the run: an `actor run` with the run's id
#      and config (a copy of the binary it may execute);
# and checks afterwards that the run's counters reconcile and that the
# replay server received transitions from the run's own actors only.
# Prints one JSON line; exits 1 when a check fails, 2 when it cannot run.
#
# Usage: sudo launch/other-user-test.sh [--keep]   (--keep: leave the run directory)
set -uo pipefail
cd "$(dirname "$0")/.."
repo=$(pwd)
keep=0
[ "${1:-}" = "--keep" ] && keep=1
die() { echo "other-user-test.sh: $*" >&2; exit 2; }
[ "$(id -u)" = 0 ] || die "needs root (it creates and removes a user)"
for b in actor learner replay-server; do
    [ -x "target/release/$b" ] || die "target/release/$b is missing (cargo build --release)"
done
command -v useradd >/dev/null && command -v runuser >/dev/null || die "needs useradd and runuser (util-linux)"

user="vima-other-$$"
tmp=$(mktemp -d /tmp/vima-other-user.XXXXXX) || die "mktemp failed"
run_id="other-user-$$"
run_pid=""
cleanup() {
    [ -n "$run_pid" ] && kill -TERM "$run_pid" 2>/dev/null && wait "$run_pid" 2>/dev/null
    userdel "$user" 2>/dev/null
    if [ "$keep" = 1 ]; then echo "other-user-test.sh: kept $tmp" >&2; else rm -rf "$tmp"; fi
}
trap cleanup EXIT
useradd --system --no-create-home --shell /usr/sbin/nologin "$user" || die "useradd $user failed"
as_other() { runuser -u "$user" -- "$@"; }

# What the other user may execute: a copy of the actor and of the config.
mkdir -p "$tmp/other"
cp target/release/actor "$tmp/other/"
# The intruder's config admits its actor id (run.actors bounds the ids an
# actor accepts), so that only the run's permissions can keep it out.
target/release/learner config-set --config configs/smoke.toml --out "$tmp/other/smoke.toml" run.actors=16 >/dev/null
chmod 755 "$tmp" "$tmp/other" "$tmp/other/actor"
chmod 644 "$tmp/other/smoke.toml"

LOCAL_STATUS_S=0 launch/local.sh --config configs/smoke.toml --minutes 1.5 --run-id "$run_id" \
    --run-dir "$tmp/run" --no-build >"$tmp/local.log" 2>&1 &
run_pid=$!

# Wait for the learner's first updates (the run's services are all up then).
deadline=$(( $(date +%s) + 120 ))
until grep -q '"step"' "$tmp/run/metrics.jsonl" 2>/dev/null; do
    kill -0 "$run_pid" 2>/dev/null || { cat "$tmp/local.log" >&2; die "the run ended before its first update"; }
    [ "$(date +%s)" -lt "$deadline" ] || die "no learner update within 120 s (see $tmp/local.log)"
    sleep 1
done

fail=()
shm_files=0 readable=() writable=()
for f in /dev/shm/iox2_*; do
    [ -e "$f" ] || continue
    shm_files=$((shm_files + 1))
    as_other test -r "$f" && readable+=("$f")
    as_other test -w "$f" && writable+=("$f")
done
[ "$shm_files" -gt 0 ] || fail+=("no iceoryx2 file in /dev/shm while the run goes on")
[ ${#readable[@]} = 0 ] || fail+=("readable by $user: ${readable[*]}")
[ ${#writable[@]} = 0 ] || fail+=("writable by $user: ${writable[*]}")
global_modes=$(stat -c '%a' /dev/shm/iox2_*.global_mgmt 2>/dev/null | sort -u | tr '\n' ' ')

listable=false
as_other ls /tmp/iceoryx2/services >/dev/null 2>&1 && listable=true
[ "$listable" = false ] || fail+=("$user can list /tmp/iceoryx2/services")
dir_writable=()
while IFS= read -r d; do
    as_other test -w "$d" && dir_writable+=("$d")
done < <(find /tmp/iceoryx2 -type d 2>/dev/null)
[ ${#dir_writable[@]} = 0 ] || fail+=("directories writable by $user: ${dir_writable[*]}")

inject_actor=9
as_other timeout 30 "$tmp/other/actor" run --config "$tmp/other/smoke.toml" --run-id "$run_id" \
    --actor-id "$inject_actor" --max-steps 200 >"$tmp/inject.log" 2>&1
inject_status=$?
inject_error=$(grep -m1 -o 'error: .*' "$tmp/inject.log" | head -c 200)
[ "$inject_status" != 0 ] && [ "$inject_status" != 124 ] || fail+=("the other user's actor ran (status $inject_status; see inject.log)")

wait "$run_pid"
run_status=$?
run_pid=""
summary="$tmp/run/summary.json"
reconciled=$(python3 -c 'import json,sys; print(str(json.load(open(sys.argv[1]))["reconciled"]).lower())' "$summary" 2>/dev/null || echo missing)
foreign=$(python3 -c '
import json, sys
s = json.load(open(sys.argv[1]))
ids = set(map(str, range(s["actors"])))
print(",".join(k for k in s["replay"]["per_actor"] if k not in ids))' "$summary" 2>/dev/null || echo missing)
[ "$run_status" = 0 ] || fail+=("the run exited with status $run_status (see local.log)")
[ "$reconciled" = true ] || fail+=("the run's counters do not reconcile: $reconciled")
[ -z "$foreign" ] || fail+=("actors not of the run reached it: $foreign")

python3 - "$shm_files" "${#readable[@]}" "${#writable[@]}" "$global_modes" "$listable" "${#dir_writable[@]}" \
    "$inject_status" "$inject_error" "$run_status" "$reconciled" "${#fail[@]}" <<'EOF'
import json, sys
a = sys.argv[1:]
print(json.dumps({
    "shm_files_checked": int(a[0]),
    "readable_by_other_user": int(a[1]),
    "writable_by_other_user": int(a[2]),
    "global_segment_modes": a[3].split(),
    "iceoryx2_dir_listable": a[4] == "true",
    "iceoryx2_dirs_writable": int(a[5]),
    "inject_actor_status": int(a[6]),
    "inject_actor_error": a[7],
    "run_status": int(a[8]),
    "run_reconciled": a[9] == "true",
    "failures": int(a[10]),
}))
EOF
if [ ${#fail[@]} -gt 0 ]; then
    printf 'other-user-test.sh: FAILED: %s\n' "${fail[@]}" >&2
    exit 1
fi
echo "other-user-test.sh: passed" >&2
