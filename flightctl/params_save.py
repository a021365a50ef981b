"""``flightctl params save FILE``: read the whole parameter set of a running daemon over
MAVLink and write it as a params YAML that ``flightctl serve --gains FILE`` loads again.

The client side of the parameter protocol, as a ground station does it: PARAM_REQUEST_LIST
(repeated each second until the first PARAM_VALUE arrives), then PARAM_REQUEST_READ by index
for any value lost on the way. It sends no HEARTBEAT, so a short-lived save never looks like
a ground station that then goes away (which would start the datalink-loss failsafe).
"""

from __future__ import annotations

import datetime as dt
import os
import sys
import time
from pathlib import Path

os.environ.setdefault("MAVLINK20", "1")

from flightctl.service.param_yaml import saved_text  # noqa: E402
from flightctl.mavlink.param_values import decode_value  # noqa: E402
from flightctl.service.parameters import PARAMETERS  # noqa: E402

#: The daemon's ids (flightctl.service.links): PX4's autopilot 1/1.
TARGET_SYSTEM, TARGET_COMPONENT = 1, 1
#: We speak as a ground-station component (MAV_COMP_ID_MISSIONPLANNER), not as MAVProxy (230).
SOURCE_SYSTEM, SOURCE_COMPONENT = 255, 190
LIST_RESEND_S, READ_RETRY_S = 1.0, 0.5


class SaveError(RuntimeError):
    """The parameters could not be read or written; the message says why."""


def fetch_parameters(url: str, timeout_s: float = 10.0) -> dict[str, float | int]:
    """Every parameter of the vehicle at ``url`` (a pymavlink connection string such as
    ``udpin:127.0.0.1:14550``), by name, INT32 decoded bytewise as PX4 sends it."""
    from pymavlink import mavutil

    try:
        conn = mavutil.mavlink_connection(url, source_system=SOURCE_SYSTEM, source_component=SOURCE_COMPONENT,
                                          dialect="common")
    except OSError as exc:
        raise SaveError(f"cannot open {url}: {exc.strerror or exc}") from None
    except Exception as exc:  # noqa: BLE001 - pymavlink raises plain exceptions for a bad URL
        raise SaveError(f"cannot open {url}: {exc}") from None
    try:
        return _collect(conn, timeout_s, url)
    finally:
        conn.close()


def _collect(conn, timeout_s: float, url: str) -> dict[str, float | int]:
    received: dict[int, tuple[str, float | int]] = {}
    count: int | None = None
    deadline = time.monotonic() + timeout_s
    last_request = last_value = -1.0e9
    while time.monotonic() < deadline:
        now = time.monotonic()
        if count is None and now - last_request >= LIST_RESEND_S:
            conn.mav.param_request_list_send(TARGET_SYSTEM, TARGET_COMPONENT)
            last_request = now
        elif count is not None and now - max(last_value, last_request) >= READ_RETRY_S:
            for index in [i for i in range(count) if i not in received][:32]:  # lost on the way
                conn.mav.param_request_read_send(TARGET_SYSTEM, TARGET_COMPONENT, b"", index)
            last_request = now
        msg = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
        if msg is None or msg.get_srcSystem() != TARGET_SYSTEM or msg.get_srcComponent() != TARGET_COMPONENT:
            continue
        last_value = time.monotonic()
        count = msg.param_count
        name = msg.param_id if isinstance(msg.param_id, str) else msg.param_id.decode("ascii", "replace")
        received[msg.param_index] = (name.split("\x00", 1)[0], decode_value(msg.param_type, msg.param_value))
        if len(received) >= count:
            return dict(received.values())
    if count is None:
        raise SaveError(f"no parameters from system {TARGET_SYSTEM} on {url} within {timeout_s:g} s "
                        "(is the daemon running, and is this its ground-station or API link?)")
    raise SaveError(f"only {len(received)} of {count} parameters arrived from {url} within {timeout_s:g} s")


def save(path: str | Path, url: str, base: str | Path, timeout_s: float = 10.0) -> int:
    """Fetch, render, check and write; returns how many parameters were saved."""
    target = Path(path)
    if not target.parent.is_dir():
        raise SaveError(f"cannot write {path}: directory {target.parent} does not exist")
    values = fetch_parameters(url, timeout_s)
    known = {spec.name16 for spec in PARAMETERS}
    extra = sorted(set(values) - known)
    if extra:
        print(f"flightctl: skipping {len(extra)} parameters this version does not know: {', '.join(extra)}",
              file=sys.stderr)
    when = dt.datetime.now(dt.timezone.utc).replace(microsecond=0).isoformat().replace("+00:00", "Z")
    header = [
        f"flightctl parameters, saved {when} by `flightctl params save` from {url}",
        f"(system {TARGET_SYSTEM}, component {TARGET_COMPONENT}): {len(known)} parameters read over MAVLink, each",
        "commented with its MAVLink name. Keys that are not MAVLink parameters come from the base file",
        f"{base}.",
        "Load with: flightctl serve --gains THIS_FILE   (flightctl fly --gains reads the gain sections only)",
        "",
    ]
    text = saved_text(values, base, header)
    try:
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(target)  # never a half-written file under the name asked for
    except OSError as exc:
        raise SaveError(f"cannot write {path}: {exc.strerror or exc}") from None
    return len(known)
