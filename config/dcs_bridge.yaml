# Parameters of the dcs_bridge node (sagtwin_ros/nodes/dcs_bridge.py), e.g. against the simulator:
#
#   sagtwin dcs-sim --port 4840 --state-dir .sagtwin/dcs-sim          # password -> .sagtwin/dcs-sim/password
#   dcs_bridge --ros-args -r __ns:=/sag --params-file config/dcs_bridge.yaml
#   # once: the simulator refuses the bridge's new certificate until it is trusted (the bridge
#   # retries and connects at its next attempt):
#   cp .sagtwin/dcs-bridge/pki/client_cert.der .sagtwin/dcs-sim/pki/trusted/
#
# Secure by default: Basic256Sha256 / SignAndEncrypt, user name + password (from a file only: a
# ROS parameter is readable by anyone on the DDS domain), the server certificate pinned, no
# insecure endpoint, no writes to the DCS. Relative paths are relative to the working directory.
/**:
  ros__parameters:
    endpoint: "opc.tcp://127.0.0.1:4840"
    tag_map: ""                               # "" = config/dcs_tags.yaml
    security_policy: "Basic256Sha256"         # Basic256Sha256 | None (None needs allow_insecure)
    security_mode: "SignAndEncrypt"           # SignAndEncrypt | Sign | None
    certificate: ""                           # client certificate; "" = generated into pki_dir
    private_key: ""
    pki_dir: ".sagtwin/dcs-bridge/pki"
    server_certificate: ".sagtwin/dcs-sim/pki/server_cert.der"   # pinned; "" = the first connection's
    username: "operator"
    password_file: ".sagtwin/dcs-sim/password"                   # never put the password itself here
    allow_insecure: false
    write_enabled: false                      # write forecast / advisory limits to the DCS
    max_age_s: 30.0                           # older source timestamps -> QUALITY_STALE
    timeout_s: 4.0
    reconnect_initial_s: 0.5                  # backoff 0.5, 1, 2, ... s
    reconnect_max_s: 30.0
    assembly_timeout_s: 2.0
    silence_timeout_s: 0.0                    # connected, no value change this long -> STALE; 0 = 6 scans
    stamp_jump_periods: 20.0                  # a source time this many scans ahead is held until ...
    stamp_confirm: 3                          # ... this many values continue it (else a bad stamp, dropped)
