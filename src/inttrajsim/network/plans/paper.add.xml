<?xml version="1.0" encoding="UTF-8"?>
<!-- Signal plan "paper" (DESIGN.md section 3): static, cycle 92 s.
     One state character per link index of the compiled network:
       0 WB right (WBTR)   1 WB through (WBTR)   2 WB through (WBT)   3 WB left (WBL)
       4 NB right (NBTR)   5 NB through (NBTR)   6 NB left (NBL)
       7 EB right (EBTR)   8 EB through (EBTR)   9 EB through (EBT)  10 EB left (EBL)
     G = protected green, g = permissive green (yields to the foes netconvert derived),
     y = yellow, r = red.
     The WB left is permissive in phase 3 (yields to EB through and right); the EB left is
     protected-only (green in phases 1-2 alone). -->
<additional>
    <tlLogic id="C" type="static" programID="paper" offset="0">
        <phase duration="12" state="rrrrrrrGGGG" name="EB leading protected left"/>
        <phase duration="3"  state="rrrrrrrGGGy" name="EBL yellow"/>
        <phase duration="40" state="GGGgrrrGGGr" name="EW through, WBL permissive"/>
        <phase duration="4"  state="yyyyrrryyyr" name="EW yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
        <phase duration="25" state="rrrrGGGrrrr" name="NB split"/>
        <phase duration="4"  state="rrrryyyrrrr" name="NB yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
    </tlLogic>
</additional>
