<?xml version="1.0" encoding="UTF-8"?>
<!-- Signal plan "permissive_lefts" (README, "The intersection"): static, cycle 89 s, no
     leading left: both University Ave lefts are permissive (g) during one 52 s EW phase, the
     EB left yielding to WB through and right, the WB left to EB through and right. NB split
     as in "paper". A what-if plan: the models never saw an EB left yield in training.
     One state character per link index of the compiled network:
       0 WB right (WBTR)   1 WB through (WBTR)   2 WB through (WBT)   3 WB left (WBL)
       4 NB right (NBTR)   5 NB through (NBTR)   6 NB left (NBL)
       7 EB right (EBTR)   8 EB through (EBTR)   9 EB through (EBT)  10 EB left (EBL)
     G = protected green, g = permissive green (yields to the foes netconvert derived),
     y = yellow, r = red. -->
<additional>
    <tlLogic id="C" type="static" programID="permissive_lefts" offset="0">
        <phase duration="52" state="GGGgrrrGGGg" name="EW through, both lefts permissive"/>
        <phase duration="4"  state="yyyyrrryyyy" name="EW yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
        <phase duration="25" state="rrrrGGGrrrr" name="NB split"/>
        <phase duration="4"  state="rrrryyyrrrr" name="NB yellow"/>
        <phase duration="2"  state="rrrrrrrrrrr" name="all red"/>
    </tlLogic>
</additional>
