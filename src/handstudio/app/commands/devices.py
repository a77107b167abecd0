"""`handstudio devices`: the depth cameras HandStudio can stream from, and what to install
for those it cannot."""
from __future__ import annotations

import json


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "devices", help="list connected depth cameras (RealSense; Kinect v2 driver status)",
        description="List the Intel RealSense cameras the SDK (pyrealsense2) sees, with their "
                    "serial numbers, and say whether the Kinect v2 driver (pylibfreenect2) "
                    "loads. Without a driver, says what to install.")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(run=run)


def run(args) -> int:
    from handstudio.engine.data.realsense import list_devices, realsense_available
    from handstudio.engine.data.sources import kinect_available

    missing = realsense_available()
    devices = [] if missing else list_devices()
    kinect = kinect_available()
    if args.json:
        print(json.dumps({"realsense": {"available": missing is None, "message": missing,
                                        "devices": devices},
                          "kinect2": {"available": kinect is None, "message": kinect}}, sort_keys=True))
        return 0
    if missing:
        print(f"RealSense: not available: {missing}")
    elif not devices:
        print("RealSense: no camera connected (pyrealsense2 loads; plug one into a USB 3 port)")
    else:
        print(f"RealSense: {len(devices)} camera(s)")
        for d in devices:
            extra = ", ".join(x for x in (d["product_line"], f"firmware {d['firmware']}" if d["firmware"] else "",
                                          f"USB {d['usb']}" if d["usb"] else "") if x)
            print(f"  {d['name']}  serial {d['serial']}" + (f"  ({extra})" if extra else ""))
    print("Kinect v2: driver loads (pylibfreenect2)" if kinect is None else f"Kinect v2: not available: {kinect}")
    return 0
