# Serial dialect of the Opotek Phocus laser: the default table that `drivers.laser.opotek.OpotekLaser`
# speaks and that `sim_backends.laser.SimOpotekLaser` answers.
#
# CHECK EVERY ENTRY AGAINST THE LASER'S MANUAL BEFORE USING THIS FILE ON A REAL LASER.
# Opotek's serial command set is not public. The commands, reply forms, line endings, baud rate and
# timeouts below are a plausible placeholder, not the vendor's protocol. A wrong command on a class 4
# laser is a safety problem, so a lab copies this file, corrects it from the manual (and a session
# with a terminal program, laser shutter closed), and names its copy in the rig file. Change data
# here, never the driver.
#
# Wire model: one request, one reply. Every command line ends with `serial.command_eol`, every reply
# line with `serial.reply_eol`. A reply is exactly one of:
#   ok      the literal `replies.ok`                        e.g.  OK
#   error   a line matching `replies.error`, with the named groups `code` (digits) and `text`
#                                                            e.g.  ERR 101 interlock open
#   fields  KEY=VALUE pairs joined by `replies.field_separator`
#                                                            e.g.  STATE=ARMED;WL=750.0;PRF=10.0;ILK=1;FAULT=0;E=12.1
# Command templates use Python format fields; `set_wavelength` takes {wavelength_nm}, `set_prf`
# takes {prf_hz}, the others take none. `keys` lists the fields a reply must carry.

name: opotek-phocus-placeholder
version: 1

serial:
  baud: 19200
  bytesize: 8
  parity: "N"
  stopbits: 1
  encoding: ascii
  command_eol: "\r"
  reply_eol: "\r\n"
  reply_timeout_s: 1.0      # per command unless the command sets its own timeout_s
  max_line_bytes: 256       # a longer reply is garbage, not a slow reply

laser:
  prf_hz: 10.0              # the Phocus fires on its internal trigger at a fixed rate
  prf_tolerance_hz: 0.05
  wavelength_min_nm: 690.0  # tuning range of the OPO
  wavelength_max_nm: 950.0
  wavelength_tolerance_nm: 0.5

commands:
  identify:       {send: "*IDN?", reply: fields, keys: [MODEL, FW]}
  status:         {send: "STATUS?", reply: fields, keys: [STATE, WL, PRF, ILK, FAULT, E]}
  set_wavelength: {send: "WL {wavelength_nm:.1f}", reply: ok, timeout_s: 5.0}   # the OPO tunes mechanically
  get_wavelength: {send: "WL?", reply: fields, keys: [WL]}
  set_prf:        {send: "PRF {prf_hz:.1f}", reply: ok}
  get_prf:        {send: "PRF?", reply: fields, keys: [PRF, TRIG]}               # confirms internal 10 Hz
  arm:            {send: "LAMP ON", reply: ok, timeout_s: 3.0}                   # flash lamp on, Q-switch closed
  disarm:         {send: "LAMP OFF", reply: ok}
  start_emission: {send: "QS ON", reply: ok}                                     # Q-switch on: light leaves the fibre
  stop_emission:  {send: "QS OFF", reply: ok}
  energy:         {send: "E?", reply: fields, keys: [E]}
  fault:          {send: "FAULT?", reply: fields, keys: [FAULT, ILK, MSG]}
  clear_fault:    {send: "FAULT CLR", reply: ok}

replies:
  ok: "OK"
  error: '^ERR (?P<code>[0-9]{1,5})(?: (?P<text>[ -~]*))?$'
  field_separator: ";"
  key_value_separator: "="
  key: '[A-Z][A-Z0-9_]{0,15}'

status:
  keys:                     # which reply field carries which quantity
    state: STATE
    wavelength_nm: WL
    prf_hz: PRF
    interlock: ILK
    fault: FAULT
    energy_mj: E
    firmware: FW
    model: MODEL
    trigger: TRIG
    fault_text: MSG
  states:                   # STATE values on the wire -> LaserState
    "OFF": "off"
    STBY: standby
    ARMED: armed
    EMIT: emitting
    FAULT: fault
  interlock_closed: "1"
  interlock_open: "0"
  no_fault: "0"             # FAULT value when there is none
  internal_trigger: INT     # TRIG value when the laser fires on its own clock
