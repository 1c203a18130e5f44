"""Adapters around pymavlink: links from connection strings, tlog files, message helpers.

Nothing here runs the control law; apps (companion, bridge, console) pass links in.
"""
