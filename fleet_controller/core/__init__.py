"""The sans-I/O core: policies, auction, FC queue rules, the UAV state machine, messages.

Nothing here imports asyncio, sockets, pymavlink or MQTT: both drivers (the fast simulator
in :mod:`fleet_controller.sim` and the asyncio runtime in :mod:`fleet_controller.runtime`)
run these objects.
"""
