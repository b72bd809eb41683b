"""Schemathesis hooks for Priority Pass (loaded by tests/abuse/schemathesis.sh).

`positive_data_acceptance` expects every request that matches the schema to be accepted (2xx) or
refused for a reason outside the request (401, 403, 404, 409, 429, 5xx). A few refusals of the
contract are 400 or 422 for a request that no JSON Schema can tell from a good one: the signature
of a payment webhook (an HMAC of the body with the provider's secret), a reference to something
that does not exist or is not the caller's (a vehicle, zones, a reused Idempotency-Key), and rules
that depend on the clock or on two fields at once (a date in the past, `to` after `from`). The
OpenAPI document names each of them in the operation's 400/422 description.

schemathesis.sh runs `--checks all --exclude-checks positive_data_acceptance`, and
`positive_data_acceptance_by_contract` below takes its place: it runs the same built-in check on
every operation and lets through only the refusals listed in CONTRACT_REFUSALS, matched by
operation, status, problem type, field and a detail that gives that reason. Any other 400/422 to
a schema-valid request still fails. (A per-operation `enabled = false` in a config file cannot
do this: a check named on the command line, as `all` names every check, wins over it.)
"""

import re

import schemathesis
from schemathesis.openapi.checks import RejectedPositiveData
from schemathesis.specs.openapi.checks import positive_data_acceptance

PROBLEMS = "https://prioritypass.example/problems/"

# operation -> [(status, problem type, field regex, detail regex)]
CONTRACT_REFUSALS = {
    # The signature cannot be forged by a generator (and no secret is configured in the tests).
    "POST /api/v1/payments/webhook": [
        (400, "bad-request", r"PP-Signature", r"signature|PP_PAYMENT_WEBHOOK_SECRET|PP-Signature"),
    ],
    "POST /api/v1/wallet/top-ups": [
        (422, "idempotency-key-reused", r"Idempotency-Key", r"was used"),
    ],
    "POST /api/v1/passes": [
        (422, "unknown-vehicle", r"vehicle_id", r"no such vehicle"),
        (422, "idempotency-key-reused", r"Idempotency-Key", r"was used"),
    ],
    "POST /api/v1/quotes": [
        (422, "unknown-vehicle", r"vehicle_id", r"no such vehicle"),
        (422, "invalid-field", r"zones", r"no such zone"),
        # Zone codes are upper-cased before they are compared: `ab` and `AB` name one zone twice.
        (422, "invalid-field", r"zones", r"is named twice"),
    ],
    "GET /api/v1/admin/reports/payouts": [
        (400, "invalid-query", r"to", r"to must be after from|at most 400 days"),
    ],
    "POST /api/v1/admin/devices": [
        (422, "invalid-field", r"zones\[\d+\]", r"unknown zone"),
    ],
    "POST /api/v1/admin/grants": [
        (422, "invalid-field", r"zones\[\d+\]", r"unknown zone"),
        (422, "invalid-field", r"to", r"to is after from|to is in the past"),
    ],
    "POST /api/v1/admin/pricing-runs": [
        (422, "invalid-field", r"zones\[\d+\]", r"unknown zone"),
        (422, "invalid-field", r"date", r"is in the past|at most a year ahead"),
    ],
    "POST /api/v1/admin/simulations": [
        (422, "invalid-field", r"to_hour", r"from_hour < to_hour"),
    ],
    "PUT /api/v1/admin/zones/{code}/policy": [
        (422, "invalid-field", r"express_share", r"target_gamma \+ express_share"),
    ],
}


def _refused_by_contract(case, response) -> bool:
    allowed = CONTRACT_REFUSALS.get(f"{case.method.upper()} {case.path}", [])
    try:
        body = response.json()
    except Exception:
        return False
    if not isinstance(body, dict):
        return False
    kind = str(body.get("type", ""))
    field = str(body.get("field", ""))
    detail = str(body.get("detail", ""))
    return any(
        response.status_code == status
        and kind == PROBLEMS + problem
        and re.fullmatch(field_re, field)
        and re.search(detail_re, detail)
        for status, problem, field_re, detail_re in allowed
    )


@schemathesis.check
def positive_data_acceptance_by_contract(ctx, response, case):
    """positive_data_acceptance, less the contract's refusals listed in CONTRACT_REFUSALS."""
    try:
        return positive_data_acceptance(ctx, response, case)
    except RejectedPositiveData:
        if _refused_by_contract(case, response):
            return None
        raise
