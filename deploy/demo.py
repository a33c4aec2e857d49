"""``mannequin demo``: for now, proves the stack is alive (a router, a session, presence of services).

The full demo (simulation, bridge, scanner and optimizer running a shape job) arrives with the
end-to-end issue; until then this is the smallest honest check of the shared layer.
"""

from __future__ import annotations

from deploy import status


def main(argv: list[str] | None = None) -> int:
    print("mannequin demo: the full closed-loop demo is not built yet; checking the Zenoh layer instead.")
    return status.main(["--local-router", *(argv or [])])
