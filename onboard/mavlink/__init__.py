"""MAVLink: the connection factory and link owner, the SI codec, the telemetry requests, the
telemetry log writer, signing.

MAVLink 2 only: ``MAVLINK20`` must be set before pymavlink is first imported anywhere in the
process, so it is set here, and every module of the project reaches pymavlink through this
package (docs/conventions.md §8).
"""

import os

os.environ["MAVLINK20"] = "1"
