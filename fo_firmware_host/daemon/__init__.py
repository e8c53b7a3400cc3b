"""The daemon: state machine, config, local API (protocol, server, client) and telemetry.

Pure cores (``state``, ``config``, ``api``) and thin edges (``server``: asyncio
sockets; ``telemetry``: a writer process; ``client``: a blocking socket
client). The control loop that drives the link wires them together.
"""
