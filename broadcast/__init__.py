"""What aircraft broadcast, shared by the vehicle (``sitl``), the controller (``fc``) and the ground
tools without their importing each other: the Zenoh payloads and keys (``wire``), ADS-B identity and
``ADSB_VEHICLE`` units (``adsb``), the receivers' rules (``reports``) and the Zenoh session (``bus``)."""
