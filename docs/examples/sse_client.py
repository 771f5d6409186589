"""Follow a site's live tracks from the SpbTrack dashboard's event stream (standard library only).

    python docs/examples/sse_client.py "http://127.0.0.1:8090/events?site=hq" [--token T] [--events N]

Prints, for each state the dashboard pushes, the site, the number of active tracks and their ids and positions
(metres, site frame). Stops after N events when ``--events`` is given.
"""

import argparse
import json
import urllib.request


def main() -> None:
    parser = argparse.ArgumentParser(description="print a site's active tracks from the dashboard's event stream")
    parser.add_argument("url", nargs="?", default="http://127.0.0.1:8090/events?site=hq")
    parser.add_argument("--token", help="the dashboard's bearer token, if it has one")
    parser.add_argument("--events", type=int, default=0, help="stop after this many events (0: never)")
    args = parser.parse_args()
    request = urllib.request.Request(args.url)
    if args.token:
        request.add_header("Authorization", f"Bearer {args.token}")
    seen = 0
    with urllib.request.urlopen(request, timeout=30) as stream:
        for raw in stream:
            line = raw.decode().strip()
            if not line.startswith("data: "):
                continue  # comments, retry hints and the blank lines between events
            state = json.loads(line[len("data: ") :])
            active = [t for t in state.get("tracks", []) if t["state"] == "active"]
            positions = [(t["id"], round(t["x"], 2), round(t["y"], 2)) for t in active]
            print(state.get("site"), len(active), positions, flush=True)
            seen += 1
            if args.events and seen >= args.events:
                return


if __name__ == "__main__":
    main()
