"""The ground station: `cmpc monitor` (app), its MAVLink link (gcs_link), separation alerts
(airspace), the web dashboard (dashboard, web/) and flight recording (recording)."""
