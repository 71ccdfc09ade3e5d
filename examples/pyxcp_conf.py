# pyxcp's configuration (a traitlets file) for the ECU's XCP slave on the bench's host-local bus:
# `controller --xcp` on `--bus virtual`, python-can's udp_multicast interface, hop limit 0.
# Use it with pyxcp's tools:  .venv/bin/xcp-info -c examples/pyxcp_conf.py   (docs/guide/xcp.md)
import os

c = get_config()  # noqa: F821 (pyxcp's loader provides it)
c.Transport.layer = "CAN"
c.Transport.timeout = 2.0
c.Transport.Can.interface = "udp_multicast"
c.Transport.Can.channel = "239.74.163.2"  # the bench's multicast group (--channel)
c.Transport.Can.Udp_Multicast.port = int(os.environ.get("MR_HIL_PORT", 43113))  # the bench's --port
c.Transport.Can.Udp_Multicast.hop_limit = 0  # this host only, as the bench
c.Transport.Can.can_id_master = 0x7F0  # master -> slave (controller --xcp-ids, first)
c.Transport.Can.can_id_slave = 0x7F1  # slave -> master (second)
c.General.connect_retries = 30  # the ECU may still be starting
