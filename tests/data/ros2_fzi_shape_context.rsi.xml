<?xml version="1.0" encoding="UTF-8" standalone="yes"?>
<!-- Our own RSI 4 context (.rsi.xml) in the shape of FZI kuka_rsi_driver's
     krl/KR_C4/ros_rsi.rsi.xml: RSIObject/ObjType upper case, ParamID; limits are ours. -->
<RSIObjects xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance">
  <RSIObject ObjType="AXISCORR" ObjTypeID="33" ObjID="AXISCORR1">
    <Inputs>
      <Input InIdx="1" OutObjID="ETHERNET1" OutIdx="1" />
    </Inputs>
    <Parameters>
      <Parameter Name="LowerLimA1" ParamID="1" ParamValue="-5.0" />
      <Parameter Name="LowerLimA2" ParamID="2" ParamValue="-5.0" />
      <Parameter Name="LowerLimA3" ParamID="3" ParamValue="-4.0" />
      <Parameter Name="LowerLimA4" ParamID="4" ParamValue="-5.0" />
      <Parameter Name="LowerLimA5" ParamID="5" ParamValue="-5.0" />
      <Parameter Name="LowerLimA6" ParamID="6" ParamValue="-5.0" />
      <Parameter Name="UpperLimA1" ParamID="13" ParamValue="5.0" />
      <Parameter Name="UpperLimA2" ParamID="14" ParamValue="5.0" />
      <Parameter Name="UpperLimA3" ParamID="15" ParamValue="3.0" />
      <Parameter Name="UpperLimA4" ParamID="16" ParamValue="5.0" />
      <Parameter Name="UpperLimA5" ParamID="17" ParamValue="5.0" />
      <Parameter Name="UpperLimA6" ParamID="18" ParamValue="5.0" />
    </Parameters>
  </RSIObject>
  <RSIObject ObjType="ETHERNET" ObjTypeID="64" ObjID="ETHERNET1">
    <Parameters>
      <Parameter Name="ConfigFile" ParamID="1" ParamValue="ros2_fzi_shape_ethernet.xml" IsRuntime="false" />
      <Parameter Name="Timeout" ParamID="1" ParamValue="40" />
      <Parameter Name="Flag" ParamID="4" ParamValue="1" />
      <Parameter Name="Precision" ParamID="8" ParamValue="4" />
    </Parameters>
  </RSIObject>
  <RSIObject ObjType="AXISCORRMON" ObjTypeID="82" ObjID="AXISCORRMON1">
    <Parameters>
      <Parameter Name="MaxA1" ParamID="1" ParamValue="6.0" />
      <Parameter Name="MaxA2" ParamID="2" ParamValue="6.0" />
      <Parameter Name="MaxA3" ParamID="3" ParamValue="6.0" />
      <Parameter Name="MaxA4" ParamID="4" ParamValue="6.0" />
      <Parameter Name="MaxA5" ParamID="5" ParamValue="6.0" />
      <Parameter Name="MaxA6" ParamID="6" ParamValue="6.0" />
      <Parameter Name="MaxE1" ParamID="7" ParamValue="6.0" />
    </Parameters>
  </RSIObject>
  <RSIObject ObjType="OV_PRO" ObjTypeID="63" ObjID="OV_PRO1" />
</RSIObjects>
