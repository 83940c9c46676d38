"""Implementations of the seams: buses (in-process, MQTT), the MAVLink vehicle, the order store."""
