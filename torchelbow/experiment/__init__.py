"""Experiments: the stretch protocol (closed loop on either simulator), torque analysis and
reflex-parameter fitting. Imports control, simulation and backends; never the app layer."""
