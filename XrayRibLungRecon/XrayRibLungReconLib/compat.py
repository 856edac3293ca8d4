"""``ScriptedLoadableModuleLogic`` inside 3D Slicer and in plain Python.

Inside Slicer the real base class comes from ``slicer.ScriptedLoadableModule``.
That module imports ``qt`` and ``ctk`` and is not part of the ``slicer-core``
wheel, so outside Slicer this file defines a small equivalent: the
parameter-node bookkeeping (``getParameterNode``, ``getAllParameterNodes``,
``createParameterNode``) over ``slicer.mrmlScene``, with the same node names,
singleton tag and ``ModuleName`` attribute, so a scene saved in one
environment opens in the other.
"""

from __future__ import annotations

__all__ = ["ScriptedLoadableModuleLogic", "IN_SLICER_APP"]

try:
    from slicer.ScriptedLoadableModule import ScriptedLoadableModuleLogic

    IN_SLICER_APP = True
except ImportError:  # plain Python (slicer-core) or no slicer at all
    IN_SLICER_APP = False

    def _scene():
        import slicer

        scene = getattr(slicer, "mrmlScene", None)
        if scene is None:
            raise RuntimeError(
                "slicer.mrmlScene is not set: outside 3D Slicer create a vtkMRMLScene "
                "and assign it to slicer.mrmlScene before using the logic"
            )
        return scene

    class ScriptedLoadableModuleLogic:
        """Plain-Python stand-in for Slicer's ``ScriptedLoadableModuleLogic``."""

        def __init__(self, parent=None):
            super().__init__()
            self.moduleName = self.__class__.__name__
            if self.moduleName.endswith("Logic"):
                self.moduleName = self.moduleName[:-5]
            self.isSingletonParameterNode = True

        def getParameterNode(self):
            """Return this module's parameter node, creating it if the scene has none."""
            scene = _scene()
            if self.isSingletonParameterNode:
                parameterNode = scene.GetSingletonNode(self.moduleName, "vtkMRMLScriptedModuleNode")
                if parameterNode:
                    if parameterNode.GetAttribute("ModuleName") != self.moduleName:
                        parameterNode.SetAttribute("ModuleName", self.moduleName)
                    return parameterNode
            else:
                found = self.getAllParameterNodes()
                if found:
                    return found[0]
            return scene.AddNode(self.createParameterNode())

        def getAllParameterNodes(self):
            """Return every parameter node of this module in the scene."""
            scene = _scene()
            nodes = []
            for index in range(scene.GetNumberOfNodesByClass("vtkMRMLScriptedModuleNode")):
                node = scene.GetNthNodeByClass(index, "vtkMRMLScriptedModuleNode")
                if node.GetAttribute("ModuleName") == self.moduleName:
                    nodes.append(node)
            return nodes

        def createParameterNode(self):
            """Create (but do not add) a new parameter node for this module."""
            scene = _scene()
            node = scene.CreateNodeByClass("vtkMRMLScriptedModuleNode")
            node.UnRegister(None)  # the Python variable owns the object now
            if self.isSingletonParameterNode:
                node.SetSingletonTag(self.moduleName)
            node.SetAttribute("ModuleName", self.moduleName)
            node.SetName(scene.GenerateUniqueName(self.moduleName))
            return node
