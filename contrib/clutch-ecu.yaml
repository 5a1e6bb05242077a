# Options of clutch-ecu (python -m ecu), for the systemd service: the keys are the long
# options without dashes; the command line and CLUTCH_ECU_<OPTION> variables win over them.
interface: socketcan
channel: can0
# J1939: the ECU's address and NAME (set identity-number to the unit's serial number and
# manufacturer-code to yours)
address: 0x20
name-identity-number: 1
name-manufacturer-code: 0
# start in listen-only beside the existing controller first; remove to take control
listen-only: true
listen-log: /var/lib/clutch-ecu/listen.log
summary-json: /var/lib/clutch-ecu/summary.json
rt-priority: 50
log-level: INFO
