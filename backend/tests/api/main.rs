//! Integration tests of the core service against a real PostgreSQL (a fresh database per test).
mod helpers;

mod auth_and_roles;
mod bad_input;
mod city_clock;
mod controllers;
mod grants;
mod ledger_props;
mod low_income_and_statements;
mod one_step;
mod payouts;
mod pricing_cycle;
mod private_cluster;
pub mod purchases;
mod routes;
mod simulation_page;
mod statement_checks;
mod test_databases;
mod tiers;
mod trust;
