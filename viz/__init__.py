"""Rerun: live timelines, recordings, replay and reports."""
