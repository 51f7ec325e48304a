<!-- Our own file in the shape of the RSI_EthernetConfig that FZI's kuka_rsi_driver ships
     (kuka_rsi_driver/krl/Common/ros_rsi_ethernet.xml): own SENTYPE "KukaRsiDriver", port
     49152, AK.A1..A6 with HOLDON=1, no Stop and no Settled channel; SEND adds DEF_Delay,
     six gear torques, the program status and the override. Values here are ours. -->
<ROOT>
  <CONFIG>
    <IP_NUMBER>127.0.0.1</IP_NUMBER>
    <PORT>49152</PORT>
    <SENTYPE>KukaRsiDriver</SENTYPE>
    <ONLYSEND>FALSE</ONLYSEND>
  </CONFIG>
  <SEND>
    <ELEMENTS>
      <ELEMENT TAG="DEF_RIst" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_RSol" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_AIPos" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_ASPos" TYPE="DOUBLE" INDX="INTERNAL" />
      <ELEMENT TAG="DEF_Delay" TYPE="LONG" INDX="INTERNAL" />
      <ELEMENT TAG="GearTorque.A1" TYPE="DOUBLE" INDX="1" />
      <ELEMENT TAG="GearTorque.A2" TYPE="DOUBLE" INDX="2" />
      <ELEMENT TAG="GearTorque.A3" TYPE="DOUBLE" INDX="3" />
      <ELEMENT TAG="GearTorque.A4" TYPE="DOUBLE" INDX="4" />
      <ELEMENT TAG="GearTorque.A5" TYPE="DOUBLE" INDX="5" />
      <ELEMENT TAG="GearTorque.A6" TYPE="DOUBLE" INDX="6" />
      <ELEMENT TAG="ProgStatus.R" TYPE="LONG" INDX="7" />
      <ELEMENT TAG="OvPro.R" TYPE="DOUBLE" INDX="8" />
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
    </ELEMENTS>
  </RECEIVE>
</ROOT>
