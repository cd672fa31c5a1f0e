"""Planners and MPC policies."""
