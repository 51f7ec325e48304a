<!-- Our own file in the shape of the RSI_EthernetConfig that kroshu's kuka_drivers ships
     (kuka_rsi_driver/krl/KSS/ros_rsi_ethernet.xml): SENTYPE "KROSHU", port 59152, SEND the
     built-ins with DEF_Delay, RECEIVE AK.A1..A6 with HOLDON=1 and a Stop channel (BOOL,
     INDX 7, HOLDON=0), no Settled channel. The IP is ours (theirs is a placeholder text). -->
<ROOT>
  <CONFIG>
    <IP_NUMBER>127.0.0.1</IP_NUMBER>
    <PORT>59152</PORT>
    <SENTYPE>KROSHU</SENTYPE>
    <ONLYSEND>FALSE</ONLYSEND>
  </CONFIG>
  <SEND>
    <ELEMENTS>
      <ELEMENT TAG="DEF_RIst" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_RSol" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_AIPos" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_ASPos" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_Delay" TYPE="LONG" INDX="INTERNAL" />
    </ELEMENTS>
  </SEND>
  <RECEIVE>
    <ELEMENTS>
      <ELEMENT TAG="AK.A1" TYPE="DOUBLE" INDX="1" HOLDON="1" />
      <ELEMENT TAG="AK.A2" TYPE="DOUBLE" INDX="2" HOLDON="1" />
      <ELEMENT TAG="AK.A3" TYPE="DOUBLE" INDX="3" HOLDON="1" />
      <ELEMENT TAG="AK.A4" TYPE="DOUBLE" INDX="4" HOLDON="1" />
      <ELEMENT TAG="AK.A5" TYPE="DOUBLE" INDX="5" HOLDON="1" />
      <ELEMENT TAG="AK.A6" TYPE="DOUBLE" INDX="6" HOLDON="1" />
      <ELEMENT TAG="Stop" TYPE="BOOL" INDX="7" HOLDON="0" />
    </ELEMENTS>
  </RECEIVE>
</ROOT>
