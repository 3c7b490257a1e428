"""The interface in Simplified Chinese (``bpy.app.translations``, locale ``zh_HANS``).

The taxonomy speaks of dougong, gong and ang, and many of Yingzao's users read Chinese
first. Blender shows these when *Preferences > Interface > Translation* is Simplified
Chinese: the panel and operator names (Blender looks operator names up in the
"Operator" context, the rest in the default one), the main buttons and settings, and
the element and damage classes. Messages built at run time (progress, errors) stay English.
"""

import bpy

from ..engine.core import taxonomy

LOCALE = "zh_HANS"

# Operator and panel names (``bl_label``): tests/addon/test_package.py checks that every one is here.
LABELS = {
    "Yingzao": "营造",
    "Photo Sets": "照片组",
    "Options": "选项",
    "Result": "成果",
    "Log": "日志",
    "Advanced": "高级",
    "Add Photo Set": "添加照片组",
    "Remove Photo Set": "移除照片组",
    "Add Sample Photo Set": "添加示例照片组",
    "Start": "开始",
    "Cancel": "取消",
    "Open Job Folder": "打开任务文件夹",
    "Import Result": "导入成果",
    "Import Yingzao Package": "导入营造成果包",
    "Yingzao Package": "营造成果包",
    "Cancel Import": "取消导入",
    "Open Previews": "打开预览图",
    "Open Report": "打开报告",
    "Elevation": "立面图",
    "Scale from Distance": "按已知距离定比例",
    "Select Objects": "选择对象",
    "Set Label": "设置标签",
    "Set up engine": "安装引擎",
    "Cancel set-up": "取消安装",
    "Repair": "修复",
    "Remove": "移除",
}

# Buttons, settings and texts the panel and preferences show.
TEXTS = {
    "Resume": "继续",
    "Re-import": "重新导入",
    "Import": "导入",
    "Report": "报告",
    "Folder": "文件夹",
    "Import Package…": "导入成果包…",
    "Name": "名称",
    "Labels": "标签",
    "Preset": "预设",
    "Device": "设备",
    "Run": "运行至",
    "Scale": "比例",
    "Job Folder": "任务文件夹",
    "Engine Options": "引擎选项",
    "Engine Python": "引擎 Python",
    "PyTorch": "PyTorch",
    "Damage": "病害",
    "Regions": "区域",
    "Share": "占比",
    "Deviation": "偏差",
    "Colour by Label": "按标签着色",
    "mm per Pixel": "毫米/像素",
    "True Distance (mm)": "实际距离（毫米）",
    "Marker Size (mm)": "标记边长（毫米）",
    "Marker IDs": "标记编号",
    "Distance (mm)": "距离（毫米）",
    "Import When Finished": "完成后自动导入",
    "Pack Textures": "打包纹理",
    "Import Cameras": "导入相机",
    "Import Points": "导入点云",
    "Photo Planes": "照片平面",
    "Cancel Grace Period": "取消等待时间",
    "No damage regions found": "未发现病害区域",
    "Depth": "深度",
    "Renders": "渲染",
    "Mesh": "网格",
}

# The taxonomy's classes, as a heritage modeler names them in Chinese.
CLASSES = {
    "background": "背景",
    "ground": "地面 / 铺装",
    "wall": "墙体 / 砌体",
    "roof": "屋顶",
    "column": "柱",
    "bracket_set": "斗拱",
    "beam": "梁 / 枋",
    "opening": "门窗洞口",
    "ornament": "装饰 / 雕刻",
    "inscription": "题刻 / 铭文",
    "vegetation": "植被",
    "stele": "碑 / 石刻",
    "none": "无病害",
    "crack": "裂缝",
    "spalling": "剥落 / 缺损",
    "biological": "生物病害（苔藓、地衣）",
    "weathering": "风化 / 变色",
}


def table() -> dict[str, dict[tuple[str, str], str]]:
    """The dictionary ``bpy.app.translations.register`` takes."""
    entries: dict[tuple[str, str], str] = {}
    for english, chinese in LABELS.items():
        entries[("Operator", english)] = chinese  # operator names are looked up in this context
        entries[("*", english)] = chinese
    for english, chinese in TEXTS.items():
        entries[("*", english)] = chinese
    for label in (*taxonomy.ELEMENTS, *taxonomy.DAMAGES):
        entries[("*", label.name)] = CLASSES[label.key]
    return {LOCALE: entries}


def register(package: str) -> None:
    bpy.app.translations.register(package, table())


def unregister(package: str) -> None:
    bpy.app.translations.unregister(package)
