"""tools/sim/link: the simulated vehicle's MAVLink2 endpoint on UDP.

- ``config``: ``MavlinkConfig`` (peer, bind, ids, ``StreamRatesConfig``), ``TruthConfig``
- ``codec``: pymavlink as a codec only (``Encoder`` per component, ``Decoder`` per datagram)
- ``streams``: per-message interval scheduler on simulated time, event streams
- ``telemetry``: outgoing messages from the world's state
- ``commands``: incoming commands, setpoints, external position, TIMESYNC
- ``vehicle_link``: ``VehicleLink``, the protocol core (bytes in, bytes out, no sockets)
- ``endpoint``: ``SimEndpoint``, the asyncio UDP server and real-time pacing
- ``truth``: ground-truth writer (``truth.npz`` + ``truth.yaml``), ``load_truth``
- ``run``: ``run_sim`` (blocking, the CLI) and ``run_sim_async``
- ``client``: ``MavClient``, a small asyncio MAVLink client for tests and benches
"""
