<?xml version="1.0" encoding="UTF-8"?>
<!-- Every lane-to-lane connection, explicit: EB/WB lane 0 = through+right (TR), 1 = through (T),
     2 = left only (L); NB lane 0 = through+right (NBTR), 1 = left (NBL). -->
<connections>
    <!-- eastbound -->
    <connection from="EB_in" to="SB_out" fromLane="0" toLane="0"/>
    <connection from="EB_in" to="EB_out" fromLane="0" toLane="0"/>
    <connection from="EB_in" to="EB_out" fromLane="1" toLane="1"/>
    <connection from="EB_in" to="NB_out" fromLane="2" toLane="1"/>
    <!-- westbound -->
    <connection from="WB_in" to="NB_out" fromLane="0" toLane="0"/>
    <connection from="WB_in" to="WB_out" fromLane="0" toLane="0"/>
    <connection from="WB_in" to="WB_out" fromLane="1" toLane="1"/>
    <connection from="WB_in" to="SB_out" fromLane="2" toLane="0"/>
    <!-- northbound -->
    <connection from="NB_in" to="EB_out" fromLane="0" toLane="0"/>
    <connection from="NB_in" to="NB_out" fromLane="0" toLane="0"/>
    <connection from="NB_in" to="WB_out" fromLane="1" toLane="1"/>
</connections>
