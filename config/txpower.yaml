# livemap-emu txpower --schedule config/txpower.yaml   (installed as /etc/livemap/txpower.yaml)
# The paper's testbed: the Wi-Fi transmit power stepped from 1 dBm to 22 dBm (3 dB apart, 10 s each), over and over.
sweep:
  from_dbm: 1
  to_dbm: 22
  step_dbm: 3
  hold_s: 10
repeat: 0        # 0: forever (as the unit runs it); N: N passes, then exit
