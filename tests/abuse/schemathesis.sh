#!/usr/bin/env bash
# Schemathesis against a running Priority Pass server: every operation of /api/openapi.json,
# once per credential (admin, driver, controller device), checking that no response is a
# server error and every response matches its documented schema.
#
#   tests/abuse/schemathesis.sh http://127.0.0.1:8080
#   env: PP_ST_ADMIN, PP_ST_DRIVER, PP_ST_DEVICE   bearer tokens (each optional)
#        PP_ST_MAX_EXAMPLES (default 15)          cases per operation and credential
#        PP_ST_MAX_TIME (default 60)              seconds per credential
# Run from the Rust test `schemathesis_finds_no_server_error_and_no_schema_violation`
# (tests/tests/abuse.rs), which starts the server and makes the tokens.
set -uo pipefail
base=${1:?usage: schemathesis.sh BASE_URL}
n=${PP_ST_MAX_EXAMPLES:-15}
max_time=${PP_ST_MAX_TIME:-60}
command -v schemathesis >/dev/null || { echo "schemathesis is not installed (pip install schemathesis)"; exit 3; }
report=$(mktemp -d)
trap 'rm -rf "$report"' EXIT
status=0
run() {
  local who=$1 token=$2; shift 2
  local args=(run "$base/api/openapi.json" --checks not_a_server_error,response_schema_conformance
    --max-examples "$n" --max-time "$max_time" --phases examples,coverage,fuzzing --seed 8
    --request-timeout 10 --workers 2 --no-shrink --suppress-health-check all --warnings off
    --exclude-path /api/v1/admin/clock --exclude-path /api/v1/auth/logout
    --report junit --report-junit-path "$report/$who.xml")
  [ -n "$token" ] && args+=(-H "Authorization: Bearer $token")
  echo "=== schemathesis as $who"
  schemathesis "${args[@]}" "$@"
  local rc=$?
  local cases fails errs
  cases=$(grep -o 'tests="[0-9]*"' "$report/$who.xml" 2>/dev/null | head -1 | tr -dc 0-9)
  fails=$(grep -o 'failures="[0-9]*"' "$report/$who.xml" 2>/dev/null | head -1 | tr -dc 0-9)
  errs=$(grep -o 'errors="[0-9]*"' "$report/$who.xml" 2>/dev/null | head -1 | tr -dc 0-9)
  echo "schemathesis-summary $who: exit=$rc operations=${cases:-?} failing_operations=${fails:-?} schemathesis_internal_errors=${errs:-?}"
  # A failing check (server error, schema violation) fails the run. Errors raised inside
  # schemathesis/hypothesis while generating data (not answers of the API) are reported only.
  if [ -z "$fails" ] || [ -z "$cases" ]; then status=1; fi
  if [ "${fails:-1}" != 0 ]; then status=1; fi
}
run anonymous ""
[ -n "${PP_ST_ADMIN:-}" ] && run admin "$PP_ST_ADMIN"
[ -n "${PP_ST_DRIVER:-}" ] && run driver "$PP_ST_DRIVER"
[ -n "${PP_ST_DEVICE:-}" ] && run device "$PP_ST_DEVICE" --include-path-regex '^/api/v1/controller/'
exit $status
