#!/usr/bin/env bash
# Schemathesis against a running Priority Pass server: every operation of /api/openapi.json,
# once per credential (anonymous, admin, driver, controller device), with every check
# (`--checks all`) over every phase (examples, coverage, fuzzing, stateful).
#
#   tests/abuse/schemathesis.sh http://127.0.0.1:8080
#   env: PP_ST_ADMIN, PP_ST_DRIVER, PP_ST_DEVICE   bearer tokens (each optional)
#        PP_ST_SPARE_ADMIN, PP_ST_SPARE_DRIVER      tokens the last run may end (each optional)
#        PP_ST_MAX_EXAMPLES (default 15)           cases per operation, phase and credential
#        PP_ST_MAX_TIME (default 60)               seconds per credential (fuzzing and stateful
#                                                  repeat until it is spent)
#
# Two operations end the caller's session: `POST /api/v1/auth/logout`, and
# `POST /api/v1/admin/clock`, which moves a simulated clock (past the sessions' expiry, up to
# 2099). They are left out of the runs per credential and tested last, each with a token of its
# own, over the examples, coverage and fuzzing phases (not stateful: nothing links to them).
#
# schemathesis.toml counts 413 (body over the route's limit) as a refusal of negative data.
# `positive_data_acceptance` is replaced by `positive_data_acceptance_by_contract`
# (schemathesis_hooks.py): the same check, less the contract's 400/422 refusals of schema-valid
# requests that the hooks list, each with its reason (nothing else is let through).
#
# Run from the Rust test `schemathesis_finds_no_failure_with_every_check`
# (tests/tests/abuse.rs), which starts the server and makes the tokens.
set -uo pipefail
here=$(cd "$(dirname "$0")" && pwd)
base=${1:?usage: schemathesis.sh BASE_URL}
n=${PP_ST_MAX_EXAMPLES:-15}
max_time=${PP_ST_MAX_TIME:-60}
command -v schemathesis >/dev/null || { echo "schemathesis is not installed (pip install schemathesis)"; exit 3; }
export SCHEMATHESIS_HOOKS="$here/schemathesis_hooks.py"
report=$(mktemp -d)
trap 'rm -rf "$report"' EXIT
cd "$report" # schemathesis keeps its cache (.schemathesis/) in the working directory
status=0
session_enders=(--exclude-path /api/v1/auth/logout --exclude-path /api/v1/admin/clock)
run() {
  local who=$1 token=$2 phases=$3; shift 3
  # One worker: with two, hypothesis' shared caches raced and raised errors of the tool itself
  # ("AST constructor recursion depth mismatch"), which would now fail the run.
  local args=(--config-file "$here/schemathesis.toml" run "$base/api/openapi.json" --checks all --exclude-checks positive_data_acceptance
    --phases "$phases" --max-examples "$n" --max-time "$max_time" --seed 8
    --request-timeout 10 --workers 1 --no-shrink --suppress-health-check all --warnings off
    --report junit --report-junit-path "$report/$who.xml")
  [ -n "$token" ] && args+=(-H "Authorization: Bearer $token")
  echo "=== schemathesis as $who"
  schemathesis "${args[@]}" "$@"
  local rc=$?
  local cases fails errs
  cases=$(grep -o 'tests="[0-9]*"' "$report/$who.xml" 2>/dev/null | head -1 | tr -dc 0-9)
  fails=$(grep -o 'failures="[0-9]*"' "$report/$who.xml" 2>/dev/null | head -1 | tr -dc 0-9)
  errs=$(grep -o 'errors="[0-9]*"' "$report/$who.xml" 2>/dev/null | head -1 | tr -dc 0-9)
  echo "schemathesis-summary $who: exit=$rc operations=${cases:-?} failing_operations=${fails:-?} errors=${errs:-?}"
  # Any failing check, or an error (an invalid schema, a crash), fails the run.
  if [ -z "$fails" ] || [ -z "$cases" ] || [ "$rc" != 0 ]; then status=1; fi
  if [ "${fails:-1}" != 0 ] || [ "${errs:-1}" != 0 ]; then status=1; fi
}
all=examples,coverage,fuzzing,stateful
run anonymous "" "$all" "${session_enders[@]}"
[ -n "${PP_ST_ADMIN:-}" ] && run admin "$PP_ST_ADMIN" "$all" "${session_enders[@]}"
[ -n "${PP_ST_DRIVER:-}" ] && run driver "$PP_ST_DRIVER" "$all" "${session_enders[@]}"
[ -n "${PP_ST_DEVICE:-}" ] && run device "$PP_ST_DEVICE" "$all" --include-path-regex '^/api/v1/controller/'
# One operation each: a few seconds are enough.
max_time=$(( max_time < 10 ? max_time : 10 ))
[ -n "${PP_ST_SPARE_DRIVER:-}" ] && run logout "$PP_ST_SPARE_DRIVER" examples,coverage,fuzzing --include-path /api/v1/auth/logout
[ -n "${PP_ST_SPARE_ADMIN:-}" ] && run clock "$PP_ST_SPARE_ADMIN" examples,coverage,fuzzing --include-path /api/v1/admin/clock
exit $status
